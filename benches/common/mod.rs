#![allow(dead_code)] // each bench uses a different part
//! Shared by the benchmarks: the devices to compare (the CPU reference, and
//! the GPU when an adapter opens — a visible SKIPPED line otherwise).

use omnisplat::gpu::{Compute, DeviceChoice};

pub fn devices(cpu_name: &str) -> Vec<(String, Compute)> {
    let mut devices = vec![(cpu_name.to_string(), Compute::Cpu)];
    match Compute::open(DeviceChoice::Gpu) {
        Ok(g) => devices.push((format!("gpu [{}]", g.device_name()), g)),
        Err(e) => eprintln!("SKIPPED: GPU benchmarks ({e})"),
    }
    devices
}

/// A size from the environment (e.g. `OMNISPLAT_BENCH_ORB_FACE=960`), or the default.
pub fn env_or(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Run `call` once on `dev` and print what one call asks of the GPU
/// (submissions, host waits, bytes each way, dispatches) and what the RTX 4080
/// cost model makes of it: the number that shows a removed round trip even
/// where only lavapipe is at hand. Nothing on the CPU path.
pub fn report_traffic(what: &str, dev: &Compute, mut call: impl FnMut()) {
    let Some(g) = dev.gpu() else { return };
    let before = g.traffic();
    call();
    let t = g.traffic().since(&before);
    let model = omnisplat::gpu::CostModel::RTX_4080.estimate(&t);
    eprintln!("{what}: per call {}; {}", t.summary(), model.summary());
}

/// Median seconds per call of `run` over `repeats` calls, after one warm-up.
pub fn median_seconds(repeats: usize, mut run: impl FnMut()) -> f64 {
    run();
    let mut times: Vec<f64> = (0..repeats)
        .map(|_| {
            let start = std::time::Instant::now();
            run();
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[repeats / 2]
}

/// Run a peer script (`benches/peers/`) when `python3` imports its packages
/// and forward its lines; otherwise a visible `SKIPPED: peer ...` line.
pub fn run_peer(script: &str, imports: &str, install: &str, args: &[String]) {
    use std::process::Command;
    let importable = Command::new("python3")
        .args(["-c", &format!("import {imports}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if !importable {
        println!("SKIPPED: peer {script} (pip install {install})");
        return;
    }
    match Command::new("python3").arg(script).args(args).output() {
        Ok(out) if out.status.success() => print!("{}", String::from_utf8_lossy(&out.stdout)),
        Ok(out) => println!(
            "SKIPPED: peer {script} failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => println!("SKIPPED: peer {script} ({e})"),
    }
}

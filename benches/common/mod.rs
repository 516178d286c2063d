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

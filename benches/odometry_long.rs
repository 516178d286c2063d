//! LiDAR odometry over a paper-length drive: the 240 sweeps (130 m: street
//! A, the stop, the turn, street B northwards) of a LiDAR-only synthetic
//! log, on the CPU path and, where an adapter opens, the GPU path; KISS-ICP
//! on the same sweeps in the same run when its Python package imports.
//!
//!     cargo bench --bench odometry_long
//!     OMNISPLAT_BENCH_ODOMETRY_FRAMES=60 cargo bench --bench odometry_long   # shorter drive
//!     cargo bench --bench odometry_long -- cpu                                # CPU path only
//!
//! First, one pass per device prints what the drive came to: ATE RMSE and
//! max after the SE(3) alignment of the positions (no scale), the end drift
//! (final position error over the true path length, both trajectories
//! relative to their first pose, no alignment), the sweeps that kept some
//! direction from the motion prior, and sweeps/s (registration only: the
//! sweeps are read before the clock starts). Then KISS-ICP's figures
//! (`benches/peers/kiss_icp_peer.py`, or a `SKIPPED: peer ...` line), then
//! criterion times the whole drive (10 samples). The log is synthesised once
//! (about 5 s) into `target/bench-odometry-long-<frames>/log` and reused.

mod common;

use std::path::PathBuf;
use std::time::Instant;

use criterion::{Criterion, SamplingMode, Throughput};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::io::pointcloud::{read_scan, PointCloud};
use omnisplat::io::trajectory::{evaluate, evaluate_aligned, read_tum};
use omnisplat::lidar::icp::axis_names;
use omnisplat::lidar::odometry::{Odometry, OdometryParams};
use omnisplat::synth::{self, SynthParams};

/// The bench log's sweeps, their start times and the truth at those times.
struct Drive {
    log: PathBuf,
    sweeps: Vec<PointCloud>,
    times: Vec<i64>,
    sweep_ns: i64,
    truth: Vec<(i64, Se3)>,
}

fn drive() -> Drive {
    let params = SynthParams {
        frames: common::env_or("OMNISPLAT_BENCH_ODOMETRY_FRAMES", 240),
        erp_width: 1024,
        lidar_only: true,
        ..Default::default()
    };
    let log = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join(format!("bench-odometry-long-{}", params.frames))
        .join("log");
    if !synth::is_complete(&log, &params) {
        let start = Instant::now();
        synth::run(&params, &log).expect("synthesize the bench log");
        eprintln!(
            "synthesised {} LiDAR-only sweeps into {} in {:.1} s",
            params.frames,
            log.display(),
            start.elapsed().as_secs_f64()
        );
    }
    let opened = omnisplat::log::open(&log).expect("open the bench log");
    let sweeps = opened
        .scans
        .iter()
        .map(|s| read_scan(&s.path).expect("read a sweep").cloud)
        .collect();
    let times: Vec<i64> = opened.scans.iter().map(|s| s.timestamp_ns).collect();
    let truth = read_tum(&log.join("gt/rig_scans.tum")).expect("read the ground truth");
    Drive {
        log,
        sweeps,
        times,
        sweep_ns: params.lidar.sweep_ns,
        truth,
    }
}

/// One pass over the drive: the trajectory (sweep start times), how many
/// sweeps coasted on the prior in some direction (and which directions),
/// and the seconds spent registering.
fn run_drive(dev: &Compute, drive: &Drive) -> (Vec<(i64, Se3)>, usize, u8, f64) {
    let start = Instant::now();
    let mut odo = Odometry::new(OdometryParams::default());
    let (mut coasting, mut axes) = (0, 0u8);
    for s in &drive.sweeps {
        let r = odo
            .register_scan(dev, s, drive.sweep_ns)
            .expect("register a sweep");
        let mask = if r.used_prior.is_some() {
            0x3f
        } else {
            r.degenerate_mask
        };
        coasting += (mask != 0) as usize;
        axes |= mask;
    }
    let poses = drive.times.iter().copied().zip(odo.trajectory()).collect();
    (poses, coasting, axes, start.elapsed().as_secs_f64())
}

/// Which criterion filters the command line gave (`-- cpu`), to run the
/// report for the same devices.
fn selected(name: &str) -> bool {
    let filters: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    filters.is_empty() || filters.iter().any(|f| name.contains(f.as_str()))
}

/// Our figures for each device, then KISS-ICP's, in the same run.
fn report(drive: &Drive, devices: &[(String, Compute)]) {
    println!();
    for (name, dev) in devices {
        if !selected(name) {
            continue;
        }
        let (poses, coasting, axes, seconds) = run_drive(dev, drive);
        let aligned = evaluate_aligned(&poses, &drive.truth).expect("poses match the truth");
        let plain = evaluate(&poses, &drive.truth).expect("poses match the truth");
        println!(
            "OURS omnisplat odometry ({name}, {} threads): {} sweeps, ATE {:.3} m (max {:.3} m) \
             after SE3 alignment, end drift {:.2} % of {:.1} m, degenerate sweeps {coasting}{}, \
             {:.2} sweeps/s ({seconds:.1} s)",
            rayon::current_num_threads(),
            poses.len(),
            aligned.rmse_m,
            aligned.max_m,
            plain.drift_percent,
            plain.path_length_m,
            if axes != 0 {
                format!(" ({})", axis_names(axes))
            } else {
                String::new()
            },
            poses.len() as f64 / seconds
        );
        common::report_traffic(
            &format!("odometry {} sweeps {name}", poses.len()),
            dev,
            || {
                run_drive(dev, drive);
            },
        );
    }
    common::run_peer(
        "benches/peers/kiss_icp_peer.py",
        "kiss_icp",
        "kiss-icp",
        &["--log".into(), drive.log.to_string_lossy().into_owned()],
    );
}

fn bench(c: &mut Criterion, drive: &Drive, devices: &[(String, Compute)]) {
    let mut group = c.benchmark_group(format!("odometry_long_{}_sweeps", drive.sweeps.len()));
    group.sample_size(10);
    group.sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::Elements(drive.sweeps.len() as u64));
    for (name, dev) in devices {
        group.bench_function(name.as_str(), |b| b.iter(|| run_drive(dev, drive)));
    }
    group.finish();
}

fn benches() {
    let drive = drive();
    let devices = common::devices("cpu");
    // `cargo test --benches` runs each benchmark once, without `--bench`:
    // no report and no peer there.
    if std::env::args().any(|a| a == "--bench") {
        report(&drive, &devices);
    }
    let mut c = Criterion::default().configure_from_args();
    bench(&mut c, &drive, &devices);
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}

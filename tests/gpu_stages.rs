//! Every stage end to end on the GPU (lavapipe in CI) and on the CPU paths
//! over one small synthetic log, with the results compared: identical where
//! the kernels are bit-exact, within a stated tolerance where f32 arithmetic
//! differs (trigonometry in colorize, Harris sums in ORB). Each stage's
//! `stage.json` must also show the device-resident shape: few host waits per
//! item, and no more read back than the stage's outputs plus scalars.

mod common;

use std::path::Path;

use omnisplat::artifacts::StageRecord;
use omnisplat::gpu::Compute;
use omnisplat::kernels::erp_cubemap::Filter;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::stages::sfm::SfmParams;
use omnisplat::synth::{self, SynthParams};

fn record(run: &Path, stage: &str) -> StageRecord {
    let path = run.join(stage).join("stage.json");
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

fn count(r: &StageRecord, key: &str) -> f64 {
    r.counts
        .get(key)
        .and_then(|v| v.as_f64())
        .unwrap_or_else(|| panic!("{}: no numeric {key}: {:?}", r.stage, r.counts))
}

fn tum(path: &Path) -> Vec<[f64; 8]> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            std::array::from_fn(|i| v[i])
        })
        .collect()
}

#[test]
fn every_stage_runs_on_the_gpu_and_agrees_with_the_cpu_paths() {
    let Some(gpu) = common::gpu_or_skip("stages end to end") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    // The SfM test's drive, shortened: 30 frames at 1024x512 (256 px faces).
    let mut p = SynthParams {
        frames: 30,
        erp_width: 1024,
        seed: 3,
        gt_samples_per_m2: 0.1,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 450;
    synth::run(&p, &log).unwrap();
    let options = |out: &Path| RunOptions {
        log: log.clone(),
        out: out.to_path_buf(),
        ingest: Default::default(),
        face_size: None,
        filter: Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: Some(log.join("gt/rig_scans.tum")),
        colorize: Default::default(),
        gt_colours: Some(log.join("gt/surface_samples.ply")),
        prism: Default::default(),
        keyframes: Default::default(),
        sfm: Some(SfmParams::default()),
        align: Default::default(),
        ground_truth_frames: Some(log.join("gt/rig_frames.tum")),
        train: None,
    };
    let (cpu_run, gpu_run) = (tmp.path().join("cpu"), tmp.path().join("gpu"));
    pipeline::run(&Compute::Cpu, &options(&cpu_run)).unwrap();
    pipeline::run(&gpu, &options(&gpu_run)).unwrap();
    let both = |stage: &str| (record(&cpu_run, stage), record(&gpu_run, stage));

    // Every GPU stage that runs kernels reports its traffic; the CPU path none.
    for stage in [
        "lidar-map",
        "keyframes",
        "cubemap",
        "sfm",
        "colorize",
        "prism",
    ] {
        let (c, g) = both(stage);
        eprintln!(
            "{stage}: gpu {} | cpu {}",
            g.gpu_traffic.summary(),
            c.gpu_traffic.summary()
        );
        assert_eq!(c.gpu_traffic, Default::default(), "{stage}");
        assert!(
            g.gpu_traffic.dispatches > 0,
            "{stage} ran no kernel on the GPU"
        );
        assert!(g.modelled_gpu_seconds.is_some(), "{stage}");
    }

    // lidar-map: the voxel grid is exact against the k-d tree, so the
    // odometry takes the same steps: poses agree to float rounding.
    let (c, g) = both("lidar-map");
    let (tc, tg) = (
        tum(&cpu_run.join("lidar-map/trajectory.tum")),
        tum(&gpu_run.join("lidar-map/trajectory.tum")),
    );
    assert_eq!(tc.len(), tg.len());
    let worst = tc
        .iter()
        .zip(&tg)
        .map(|(a, b)| (1..4).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max);
    eprintln!("lidar-map: worst position difference {worst:.2e} m");
    assert!(worst < 1e-4, "lidar-map poses differ by {worst} m");
    // A pose 1e-5 m apart can move a point across a voxel boundary, where
    // the capped map keeps or drops it: the maps agree to a few points.
    let (mc, mg) = (count(&c, "map_points"), count(&g, "map_points"));
    assert!(
        (mc - mg).abs() <= (1e-4 * mc).max(2.0),
        "lidar-map points: cpu {mc}, gpu {mg}"
    );
    // The whole ICP loop of a scan runs on the device: one wait per scan
    // (none for the first, which only seeds the map), and only the final
    // state of each registration comes back (96 bytes).
    let scans = count(&g, "scans");
    assert!(
        (g.gpu_traffic.host_waits as f64) <= scans,
        "lidar-map waited {} times for {scans} scans",
        g.gpu_traffic.host_waits
    );
    assert!(
        (g.gpu_traffic.bytes_read_back as f64) <= 96.0 * scans,
        "lidar-map read back {} bytes for {scans} scans",
        g.gpu_traffic.bytes_read_back
    );

    // keyframes: FAST is an integer test and the selection is by score with
    // ties by position, so the same frames are chosen.
    let kc = std::fs::read(cpu_run.join("keyframes/keyframes.json")).unwrap();
    let kg = std::fs::read(gpu_run.join("keyframes/keyframes.json")).unwrap();
    assert_eq!(kc, kg, "keyframes differ between the CPU and GPU paths");
    let (_, g) = both("keyframes");
    let frames = count(&g, "frames");
    eprintln!(
        "keyframes: {} host waits for {frames} frames",
        g.gpu_traffic.host_waits
    );
    // One wait per chunk of eight frames for the features (detection,
    // selection and description in one batch), one per frame matched.
    assert!(
        (g.gpu_traffic.host_waits as f64) <= frames + (frames / 8.0).ceil() + 2.0,
        "keyframes waited {} times for {frames} frames",
        g.gpu_traffic.host_waits
    );

    // cubemap: one wait per panorama; the faces are what comes back.
    let (_, g) = both("cubemap");
    let panoramas = count(&g, "frames");
    assert_eq!(g.gpu_traffic.host_waits as f64, panoramas);
    let side = 1024.0 / 4.0; // the default face: a quarter of the ERP width
    let face_bytes = count(&g, "faces") * side * side * 4.0;
    assert_eq!(g.gpu_traffic.bytes_read_back as f64, face_bytes);

    // sfm: the same keyframes register; pose accuracy as good on both paths.
    let (c, g) = both("sfm");
    for key in ["registered_keyframes", "keyframes"] {
        assert_eq!(count(&c, key), count(&g, key), "sfm {key}");
    }
    let (pc, pg) = (count(&c, "points"), count(&g, "points"));
    assert!(
        (pc - pg).abs() <= 0.02 * pc,
        "sfm points: cpu {pc}, gpu {pg}"
    );
    for key in ["median_rotation_error_deg", "centre_error_percent"] {
        let (a, b) = (count(&c, key), count(&g, key));
        eprintln!("sfm {key}: cpu {a}, gpu {b}");
        assert!(b <= 2.0 * a.max(0.01), "sfm {key}: cpu {a}, gpu {b}");
    }
    // One wait per extracted image (pyramid, detection, selection and
    // description in one batch: only keypoints and descriptors come back),
    // a few for matching and loop scoring, not one per kernel.
    let faces = count(&g, "faces_total");
    eprintln!(
        "sfm: {} host waits for {faces} faces",
        g.gpu_traffic.host_waits
    );
    assert!(
        (g.gpu_traffic.host_waits as f64) <= faces + 8.0,
        "sfm waited {} times for {faces} faces",
        g.gpu_traffic.host_waits
    );

    // colorize: same frames chosen for nearly every point; colours within a
    // level or two where f32 trigonometry moves a sample across a texel.
    let (c, g) = both("colorize");
    let (nc, ng) = (count(&c, "colorized_points"), count(&g, "colorized_points"));
    assert!(
        (nc - ng).abs() <= 0.005 * nc,
        "colorized: cpu {nc}, gpu {ng}"
    );
    let (ec, eg) = (
        count(&c, "median_colour_error"),
        count(&g, "median_colour_error"),
    );
    assert!(
        (ec - eg).abs() <= 1.0,
        "median colour error: cpu {ec}, gpu {eg}"
    );
    assert_eq!(
        g.gpu_traffic.host_waits, 1,
        "colorize waits once, at the end"
    );

    // prism: bit-exact on the same input; the inputs differ by the colorize
    // tolerance, so compare the counts, and the selection on one input.
    let (c, g) = both("prism");
    let (kc, kg) = (count(&c, "kept_points"), count(&g, "kept_points"));
    assert!(
        (kc - kg).abs() <= 0.01 * kc,
        "prism kept: cpu {kc}, gpu {kg}"
    );
    assert!(
        g.gpu_traffic.host_waits <= 3,
        "prism waits {}",
        g.gpu_traffic.host_waits
    );
    let cloud = omnisplat::io::pointcloud::read_scan(&cpu_run.join("colorize/coloured_map.ply"))
        .unwrap()
        .cloud;
    let rgb = cloud.rgb.expect("coloured map has colours");
    let options = omnisplat::kernels::prism::PrismOptions::default();
    let on_gpu = omnisplat::kernels::prism::sweep(&gpu, &rgb, &options, &[1, 10]).unwrap();
    let on_cpu = omnisplat::kernels::prism::sweep(&Compute::Cpu, &rgb, &options, &[1, 10]).unwrap();
    assert_eq!(on_gpu, on_cpu);
}

/// A device that fills up mid-stage: a typed error naming the stage and the
/// buffer, a non-zero exit without a panic, nothing published for that
/// stage (its `.partial` folder holds only the error), and the next run
/// completes it.
#[test]
fn running_out_of_device_memory_mid_stage_is_a_clear_error_and_the_next_run_recovers() {
    if common::gpu_or_skip("device out of memory").is_none() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    let mut p = SynthParams {
        frames: 3,
        erp_width: 128,
        seed: 2,
        gt_samples_per_m2: 0.2,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 360;
    synth::run(&p, &log).unwrap();
    let run = tmp.path().join("run");
    let omnisplat = |oom: Option<&str>| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_omnisplat"));
        c.args([
            "--device",
            "gpu",
            "run",
            "--no-sfm",
            "--face-size",
            "16",
            "--log",
        ])
        .arg(&log)
        .arg("--out")
        .arg(&run);
        c.env("XDG_RUNTIME_DIR", std::env::temp_dir());
        if let Some(n) = oom {
            c.env("OMNISPLAT_GPU_OOM_AFTER", n);
        }
        c.output().unwrap()
    };
    // lidar-map is the first stage with kernels; 12 allocations is mid-stage.
    let out = omnisplat(Some("12"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a full device did not fail the run");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains("out of memory"), "{stderr}");
    assert!(stderr.contains("stage lidar-map"), "{stderr}");
    assert!(
        stderr.contains("buffer '"),
        "the error names no buffer: {stderr}"
    );
    assert!(
        run.join("ingest/stage.json").exists(),
        "the stage before is kept"
    );
    assert!(
        !run.join("lidar-map").exists(),
        "a failed stage was published"
    );
    let partial = run.join("lidar-map.partial");
    let entries: Vec<_> = std::fs::read_dir(&partial)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(entries, ["error.txt"], "{entries:?}");
    // With room on the device the next run redoes the stage and goes on.
    let out = omnisplat(None);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(run.join("lidar-map/stage.json").exists());
    assert!(!partial.exists());
}

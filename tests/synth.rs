//! The synthetic log: determinism, layout, and ground truth that agrees with
//! what the camera and the LiDAR recorded.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use glam::DVec3;
use omnisplat::geometry::erp;
use omnisplat::io::pointcloud::read_scan;
use omnisplat::log;
use omnisplat::synth::{self, render, scene::Scene, trajectory, SynthParams};

fn small_params(seed: u64) -> SynthParams {
    let mut p = SynthParams {
        frames: 3,
        erp_width: 256,
        seed,
        gt_samples_per_m2: 0.5,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 720;
    p
}

fn files_of(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_other_seed_other_scene() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    synth::run(&small_params(5), a.path()).unwrap();
    synth::run(&small_params(5), b.path()).unwrap();
    synth::run(&small_params(6), c.path()).unwrap();
    let (fa, fb, fc) = (files_of(a.path()), files_of(b.path()), files_of(c.path()));
    assert!(fa.contains_key(Path::new("stitching/000002.png")));
    assert!(fa.contains_key(Path::new("pcd/000000.pcd")));
    assert!(fa.contains_key(Path::new("gt/surface_samples.ply")));
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(
            v == &fb[k],
            "{} differs between two runs with the same seed",
            k.display()
        );
    }
    assert_ne!(
        fa[Path::new("stitching/000000.png")],
        fc[Path::new("stitching/000000.png")]
    );
}

#[test]
fn the_log_reads_back_through_the_pair360_reader() {
    let dir = tempfile::tempdir().unwrap();
    let params = small_params(1);
    synth::run(&params, dir.path()).unwrap();
    let log = log::open(dir.path()).unwrap();
    assert_eq!(log.layout, "pair360");
    assert_eq!(log.frames.len(), 3);
    assert_eq!(log.scans.len(), 3);
    // Timestamps: integer ns, 10 Hz, camera 18-22 ms after each sweep starts.
    for (f, s) in log.frames.iter().zip(&log.scans) {
        let d = f.timestamp_ns - s.timestamp_ns;
        assert!((18_000_000..=22_000_000).contains(&d), "offset {d}");
    }
    let truth = synth::true_extrinsic();
    let p = DVec3::new(3.0, -1.0, 0.5);
    assert!((log.t_cam_lidar.transform_point(p) - truth.transform_point(p)).length() < 1e-9);
    // Realistic, not identity: LiDAR forward (x) is the panorama's forward (z), roughly.
    let fwd = log.t_cam_lidar.transform_vector(DVec3::X);
    assert!(fwd.z > 0.99 && fwd.angle_between(DVec3::Z) > 0.005);
    let scan = read_scan(&log.scans[0].path).unwrap();
    let times = scan.cloud.time_offset_ns.as_ref().unwrap();
    assert!(times.iter().all(|&t| (0..100_000_000).contains(&t)));
    assert!(scan.cloud.intensity.is_some());
    assert!(scan.cloud.len() > 5_000, "{} points", scan.cloud.len());
}

/// A LiDAR point carried into the camera by the GT poses and extrinsic lands
/// on the ERP pixel whose ray sees the same surface at the same distance.
#[test]
fn lidar_points_land_on_the_pixels_that_see_them() {
    let dir = tempfile::tempdir().unwrap();
    let params = small_params(3);
    synth::run(&params, dir.path()).unwrap();
    let log = log::open(dir.path()).unwrap();
    let scene = Scene::campus(params.seed);
    let lidar_from_cam = log.t_cam_lidar.inverse();
    let origin = synth::EPOCH_NS;

    // The GT CSV agrees with the trajectory the synthesizer used.
    let row: Vec<f64> = csv::Reader::from_path(dir.path().join("gt/rig_frames.csv"))
        .unwrap()
        .records()
        .nth(1)
        .unwrap()
        .unwrap()
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    let frame_pose = trajectory::rig_pose(log.frames[1].timestamp_ns - origin);
    assert!((DVec3::new(row[2], row[3], row[4]) - frame_pose.translation).length() < 1e-9);

    let mut checked = 0;
    let mut agree = 0;
    let mut errors = Vec::new();
    let mut pixel_errors = Vec::new();
    for k in 0..2 {
        let frame = &log.frames[k];
        let world_from_cam = trajectory::rig_pose(frame.timestamp_ns - origin) * lidar_from_cam;
        let cam_from_world = world_from_cam.inverse();
        let (w, h) = (params.erp_width, params.erp_width / 2);
        let (_, depth) = render::render_erp(&scene, &world_from_cam, w);
        let scan = read_scan(&log.scans[k].path).unwrap().cloud;
        let times = scan.time_offset_ns.unwrap();
        for (i, p) in scan.points.iter().enumerate().step_by(7) {
            let t = log.scans[k].timestamp_ns - origin + times[i];
            let world = trajectory::rig_pose(t).transform_point(DVec3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            let c = cam_from_world.transform_point(world);
            let (u, v) = erp::pixel_from_ray(c, w, h);
            let (x, y) = (
                (u.round() as i64).rem_euclid(w as i64) as usize,
                (v.round().clamp(0.0, h as f64 - 1.0)) as usize,
            );
            let range = c.length();
            // The rendered depth of the pixel it lands on (a pixel of this
            // small test image spans 1.4°, so allow for the footprint) ...
            let d_pixel = depth[y * w as usize + x] as f64;
            pixel_errors.push((d_pixel - range).abs() / range.max(1.0));
            // ... and the exact ray through (u, v), the synthetic depth without
            // pixel quantisation: the point must lie on the surface it sees.
            let ray = world_from_cam.transform_vector(erp::ray_from_pixel(u, v, w, h));
            let seen = scene
                .intersect(world_from_cam.translation, ray, 1000.0)
                .map_or(f64::INFINITY, |hit| hit.t);
            checked += 1;
            let err = (seen - range).abs();
            if err < 0.1 {
                agree += 1;
            }
            errors.push(err);
        }
    }
    errors.sort_by(f64::total_cmp);
    pixel_errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let pixel_median = pixel_errors[pixel_errors.len() / 2];
    let share = agree as f64 / checked as f64;
    eprintln!(
        "{checked} points: {:.1}% within 10 cm of the camera's surface, median |error| {median:.3} m; \
         rendered-depth median relative error {pixel_median:.3}",
        100.0 * share
    );
    assert!(checked > 1000);
    // Range noise is σ = 2 cm; what is left is occlusion between the two viewpoints.
    assert!(median < 0.03, "median depth disagreement {median} m");
    assert!(
        share > 0.9,
        "only {:.1}% of LiDAR points agree with the camera depth",
        100.0 * share
    );
    assert!(
        pixel_median < 0.05,
        "rendered depth disagrees: median relative error {pixel_median}"
    );
}

#[test]
fn the_drive_includes_a_stop_and_a_turn() {
    let p = SynthParams::default();
    let t = |i: u32| synth::frame_time_ns(p.seed, i);
    let positions: Vec<DVec3> = (0..p.frames)
        .map(|i| trajectory::rig_pose(t(i)).translation)
        .collect();
    let steps: Vec<f64> = positions
        .windows(2)
        .map(|w| (w[1] - w[0]).length())
        .collect();
    assert!(
        steps.iter().filter(|&&s| s < 1e-6).count() >= 5,
        "no stop: {steps:?}"
    );
    assert!(
        steps.iter().cloned().fold(0.0, f64::max) > 0.6,
        "never fast"
    );
    let yaw_end = trajectory::path(trajectory::distance(t(p.frames - 1) as f64 * 1e-9)).2;
    assert!(yaw_end > 1.2, "no turn");
}

#[test]
fn bad_parameters_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = small_params(1);
    p.frames = 0;
    assert!(synth::run(&p, dir.path()).is_err());
    let mut p = small_params(1);
    p.erp_width = 101;
    assert!(synth::run(&p, dir.path()).is_err());
}

/// `lidar_only` skips the ERP frames and writes everything else a LiDAR
/// pipeline reads as the same bytes as a full synthesis with the same seed.
#[test]
fn a_lidar_only_log_has_the_full_logs_sweeps_and_no_frames() {
    let full = tempfile::tempdir().unwrap();
    let lidar = tempfile::tempdir().unwrap();
    synth::run(&small_params(5), full.path()).unwrap();
    let params = SynthParams {
        lidar_only: true,
        ..small_params(5)
    };
    let report = synth::run(&params, lidar.path()).unwrap();
    assert_eq!((report.frames, report.scans), (0, 3));
    let (ff, fl) = (files_of(full.path()), files_of(lidar.path()));
    let shared = [
        "pcd/000000.pcd",
        "pcd/000001.pcd",
        "pcd/000002.pcd",
        "LIDAR.csv",
        "calibration.json",
        "gt/rig_scans.csv",
        "gt/rig_scans.tum",
        "gt/T_cam_lidar.json",
        "gt/surface_samples.ply",
    ];
    for name in shared {
        let k = Path::new(name);
        assert!(fl.contains_key(k), "{name} missing from the LiDAR-only log");
        assert!(
            fl[k] == ff[k],
            "{name} differs between the full and the LiDAR-only log"
        );
    }
    // Nothing of the frames: no images, no CAM.csv, no frame ground truth.
    for k in fl.keys() {
        let name = k.to_string_lossy();
        assert!(
            shared.contains(&name.as_ref()) || name == "gt/synth.json",
            "unexpected file {name} in the LiDAR-only log"
        );
    }
    assert!(!lidar.path().join("stitching").exists());
    // It reads back as a log with sweeps and no frames.
    let log = log::open(lidar.path()).unwrap();
    assert_eq!((log.frames.len(), log.scans.len()), (0, 3));
    let times = |l: &log::Log| l.scans.iter().map(|s| s.timestamp_ns).collect::<Vec<_>>();
    assert_eq!(times(&log), times(&log::open(full.path()).unwrap()));
    // Complete for its own parameters only.
    assert!(synth::is_complete(lidar.path(), &params));
    assert!(!synth::is_complete(lidar.path(), &small_params(5)));
    // Without LIDAR.csv nothing would time the sweeps: an error, not a panic.
    std::fs::remove_file(lidar.path().join("LIDAR.csv")).unwrap();
    assert!(log::open(lidar.path()).is_err());
}

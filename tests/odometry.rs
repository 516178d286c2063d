//! ICP and odometry on synthetic sweeps with known motion.

mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::io::pointcloud::PointCloud;
use omnisplat::kernels::voxel_grid::NeighbourIndex;
use omnisplat::lidar::icp::{register, IcpOptions, MapView};
use omnisplat::lidar::odometry::{Odometry, OdometryParams};
use omnisplat::lidar::voxel_map::voxel_downsample;
use omnisplat::synth::{self, lidar, scene::Scene, trajectory};

/// A sweep taken while the rig stands still (the stop at 1.6-2.6 s).
fn static_sweep(azimuth_steps: u32) -> Vec<DVec3> {
    let scene = Scene::campus(1);
    let model = lidar::LidarModel {
        azimuth_steps,
        ..Default::default()
    };
    let cloud = lidar::sweep(&scene, &model, 1, 0, 1_700_000_000);
    cloud
        .points
        .iter()
        .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect()
}

fn to_f32(points: &[DVec3]) -> Vec<[f32; 3]> {
    points.iter().map(|p| p.as_vec3().to_array()).collect()
}

#[test]
fn icp_recovers_a_known_transform_of_a_sweep() {
    let target = static_sweep(900);
    let truth = Se3::new(
        DQuat::from_rotation_z(1.5f64.to_radians()) * DQuat::from_rotation_x(0.01),
        DVec3::new(0.6, -0.3, 0.05),
    );
    // The source is another sweep of the same scene (a different azimuth
    // sampling, so no source point is a target point), with 2 cm of
    // deterministic noise, cut to the half-space x > -5 m (partial overlap:
    // the target sees all around), then moved by truth^-1, so registering
    // it onto the target must give truth.
    let other = static_sweep(700);
    let noise = omnisplat::kernels::conformance::random_words(3 * other.len() as u64, 5);
    let jitter = |w: u32| 0.02 * ((w >> 8) as f64 / (1u32 << 24) as f64 - 0.5) * 2.0;
    let source: Vec<DVec3> = other
        .iter()
        .enumerate()
        .filter(|(_, p)| p.x > -5.0)
        .map(|(i, &p)| {
            let n = DVec3::new(
                jitter(noise[3 * i]),
                jitter(noise[3 * i + 1]),
                jitter(noise[3 * i + 2]),
            );
            truth.inverse().transform_point(p + n)
        })
        .collect();
    assert!(
        source.len() < other.len() * 9 / 10,
        "the crop keeps {} of {}",
        source.len(),
        other.len()
    );
    let source = voxel_downsample(&source, 1.5);
    for compute in common::all_devices("icp") {
        let index = NeighbourIndex::build(&compute, &to_f32(&target), 2.0).unwrap();
        let r = register(
            &MapView {
                index: &index,
                points: &target,
                normals: None,
            },
            &source,
            Se3::IDENTITY,
            2.0,
            0.3,
            &IcpOptions::default(),
        )
        .unwrap();
        let err = r.pose.inverse() * truth;
        let (t_err, r_err) = (
            err.translation.length(),
            err.rotation.angle_between(DQuat::IDENTITY).to_degrees(),
        );
        eprintln!(
            "{}: {} iterations, {} correspondences, error {t_err:.4} m {r_err:.4} deg",
            compute.device_name(),
            r.iterations,
            r.correspondences
        );
        assert!(r.converged);
        // Measured: 9.4 mm and 0.033 deg on both paths (the noise and the
        // different sampling leave a small bias); about twice that fails.
        assert!(
            t_err < 0.02 && r_err < 0.07,
            "{}: ICP off by {t_err} m, {r_err} deg",
            compute.device_name()
        );
    }
}

#[test]
fn a_flat_plane_keeps_the_prior_in_the_directions_it_cannot_see() {
    // Only the ground, sampled twice at random: x, y and yaw are unobservable.
    let words = omnisplat::kernels::conformance::random_words(8000, 3);
    let u = |w: u32| w as f64 / u32::MAX as f64 * 15.0 - 7.5;
    let plane: Vec<DVec3> = words[..4000]
        .chunks(2)
        .map(|c| DVec3::new(u(c[0]), u(c[1]), 0.0))
        .collect();
    let moved: Vec<DVec3> = words[4000..]
        .chunks(2)
        .map(|c| DVec3::new(u(c[0]), u(c[1]), 0.2))
        .collect();
    let normals = vec![Some(DVec3::Z); plane.len()];
    let index = NeighbourIndex::build(&Compute::Cpu, &to_f32(&plane), 1.0).unwrap();
    let r = register(
        &MapView {
            index: &index,
            points: &plane,
            normals: Some(&normals),
        },
        &moved,
        Se3::IDENTITY,
        1.0,
        0.3,
        &IcpOptions::default(),
    )
    .unwrap();
    assert!(r.degenerate_directions >= 3, "{r:?}");
    // Exactly the in-plane ones: x, y and yaw (rz); roll, pitch and height
    // are seen.
    assert_eq!(
        omnisplat::lidar::icp::axis_names(r.degenerate_axes),
        "rz+tx+ty",
        "{r:?}"
    );
    // Height is observable and recovered; the in-plane motion does not jump.
    assert!(
        (r.pose.translation.z + 0.2).abs() < 0.01,
        "{:?}",
        r.pose.translation
    );
    assert!(
        r.pose.translation.truncate().length() < 1e-9,
        "in-plane motion left the prior: {:?}",
        r.pose.translation
    );
}

#[test]
fn odometry_follows_the_synthetic_drive() {
    let scene = Scene::campus(4);
    let model = lidar::LidarModel {
        azimuth_steps: 900,
        ..Default::default()
    };
    let mut odo = Odometry::new(OdometryParams::default());
    let sweeps = 24;
    for i in 0..sweeps {
        let cloud = lidar::sweep(&scene, &model, 4, i, synth::scan_time_ns(&model, i as u32));
        let r = odo
            .register_scan(&Compute::Cpu, &cloud, model.sweep_ns)
            .unwrap();
        assert!(
            r.used_prior.is_none() || i == 0,
            "scan {i}: {:?}",
            r.used_prior
        );
    }
    let est = odo.trajectory();
    let first = trajectory::rig_pose(0).inverse();
    let mut worst = 0.0f64;
    let mut sse = 0.0;
    for (i, e) in est.iter().enumerate() {
        let g = first * trajectory::rig_pose(synth::scan_time_ns(&model, i as u32));
        let d = (e.translation - g.translation).length();
        worst = worst.max(d);
        sse += d * d;
    }
    let ate = (sse / est.len() as f64).sqrt();
    let travelled = (trajectory::rig_pose(synth::scan_time_ns(&model, sweeps as u32 - 1))
        .translation
        - trajectory::rig_pose(0).translation)
        .length();
    eprintln!(
        "{sweeps} sweeps, {travelled:.2} m: ATE {ate:.3} m, worst position error {worst:.3} m"
    );
    assert!(travelled > 4.0);
    assert!(
        // Measured: ATE 0.099 m, worst 0.121 m.
        ate < 0.15 && worst < 0.24,
        "odometry off: ATE {ate} m, worst {worst} m over {travelled} m"
    );
}

#[test]
fn too_few_points_use_the_motion_prior() {
    let mut odo = Odometry::new(OdometryParams::default());
    let sparse = PointCloud {
        points: vec![[5.0, 0.0, 0.0]; 10],
        ..Default::default()
    };
    odo.register_scan(&Compute::Cpu, &sparse, 100_000_000)
        .unwrap();
    let r = odo
        .register_scan(&Compute::Cpu, &sparse, 100_000_000)
        .unwrap();
    assert!(r.used_prior.is_some());
    let empty = PointCloud::default();
    let r = odo
        .register_scan(&Compute::Cpu, &empty, 100_000_000)
        .unwrap();
    assert!(r.used_prior.is_some());
    assert!(odo
        .trajectory()
        .iter()
        .all(|p| p.translation.length() < 1e-9));
}

/// The real scan pair in ../shared (when present): register source onto
/// target from the identity and compare with the pair's ground truth.
#[test]
fn real_scan_pair_registers_close_to_its_ground_truth() {
    let Some((source, target, truth)) =
        common::real_lidar_pair("real_scan_pair_registers_close_to_its_ground_truth")
    else {
        return;
    };
    let mut map = omnisplat::lidar::voxel_map::VoxelMap::new(0.5, 20);
    map.add(&voxel_downsample(&target, 0.25));
    let (map_points, normals) = map.points_with_normals();
    let src = voxel_downsample(&source, 0.75);
    let index = NeighbourIndex::build(&Compute::Cpu, &to_f32(&map_points), 1.5).unwrap();
    let options = IcpOptions {
        convergence: 1e-6,
        ..Default::default()
    };
    let r = register(
        &MapView {
            index: &index,
            points: &map_points,
            normals: Some(&normals),
        },
        &src,
        Se3::IDENTITY,
        1.5,
        0.3,
        &options,
    )
    .unwrap();
    let err = r.pose.inverse() * truth;
    let (t_err, r_err) = (
        err.translation.length(),
        err.rotation.angle_between(DQuat::IDENTITY).to_degrees(),
    );
    eprintln!(
        "real pair: {} iterations, error {t_err:.4} m, {r_err:.4} deg (truth moves {:.3} m, {:.3} deg; estimate {:.3} m, {:.3} deg)",
        r.iterations,
        truth.translation.length(),
        truth.rotation.angle_between(DQuat::IDENTITY).to_degrees(),
        r.pose.translation.length(),
        r.pose.rotation.angle_between(DQuat::IDENTITY).to_degrees()
    );
    // Measured: 2.7 mm and 0.24 deg; about twice that fails.
    assert!(
        t_err < 0.006 && r_err < 0.5,
        "real pair off by {t_err} m, {r_err} deg"
    );
}

/// `lidar-map` on a LiDAR-only synthetic log of `scene`: ingest, then the
/// stage, as `omnisplat run` would; returns its record and its scans.csv.
fn lidar_map_on(
    scene: synth::scene::SceneKind,
    frames: u32,
) -> (omnisplat::artifacts::StageRecord, String) {
    use omnisplat::stages::{ingest, lidar_map, run_stage, Context, Reuse};
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log");
    let mut params = synth::SynthParams {
        frames,
        seed: 2,
        lidar_only: true,
        scene,
        gt_samples_per_m2: 0.1,
        ..Default::default()
    };
    params.lidar.azimuth_steps = 900;
    synth::run(&params, &log).unwrap();
    let run = dir.path().join("run");
    let (ingested, _) = ingest::run(
        &Compute::Cpu,
        &log,
        &ingest::IngestParams::default(),
        &run.join("ingest"),
    )
    .unwrap();
    assert_eq!(
        ingested.log.frames.len(),
        0,
        "a LiDAR-only log has no frames"
    );
    let stage = lidar_map::LidarMapStage {
        params: OdometryParams::default(),
        dense_map: Default::default(),
        ground_truth: Some(log.join("gt/rig_scans.tum")),
    };
    let out = run_stage(
        &Context::new(&Compute::Cpu, &run),
        &stage,
        &run.join("lidar-map"),
        Reuse::Never,
    )
    .unwrap();
    let csv = std::fs::read_to_string(run.join("lidar-map/scans.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        frames as usize + 1,
        "one row per sweep"
    );
    (out.record, csv)
}

/// The featureless tunnel: the stage completes, every sweep that coasted
/// along the axis is counted with its direction, and stage.json says the
/// map is prior-dominated. The campus street, with the same code and
/// sweeps as dense, gets no such warning.
#[test]
fn a_featureless_tunnel_is_reported_as_prior_dominated_and_the_street_is_not() {
    let dominated = |r: &omnisplat::artifacts::StageRecord| {
        r.warnings.iter().any(|w| w.contains("prior-dominated"))
    };
    let frames = 10;
    let (tunnel, csv) = lidar_map_on(synth::scene::SceneKind::Tunnel, frames);
    let along = tunnel.counts["coasting_scans_tx"].as_u64().unwrap();
    // The CSV names the direction of every sweep counted.
    let rows_tx = csv.lines().skip(1).filter(|l| l.contains(",tx,")).count() as u64;
    eprintln!(
        "tunnel: {along} of {frames} sweeps coasted along the axis; counts {:?}",
        tunnel.counts
    );
    assert_eq!(rows_tx, along, "{csv}");
    assert!(
        along as f64 > omnisplat::stages::lidar_map::PRIOR_DOMINATED_SHARE * frames as f64,
        "{csv}"
    );
    for other in ["rx", "ry", "rz", "ty", "tz"] {
        assert_eq!(
            tunnel.counts[&format!("coasting_scans_{other}")],
            0,
            "{other} is constrained in the tunnel: {csv}"
        );
    }
    assert_eq!(tunnel.counts["prior_dominated"], true);
    assert!(dominated(&tunnel), "{:?}", tunnel.warnings);

    let (street, csv) = lidar_map_on(synth::scene::SceneKind::Campus, frames);
    eprintln!("street: counts {:?}", street.counts);
    assert_eq!(street.counts["prior_dominated"], false, "{csv}");
    assert!(!dominated(&street), "{:?}", street.warnings);
    // And it is measured, not coasted: the ground truth agrees (measured:
    // 0.052 m over the 4.3 m of these 10 sweeps).
    assert!(street.counts["ate_rmse_m"].as_f64().unwrap() < 0.1, "{csv}");
}

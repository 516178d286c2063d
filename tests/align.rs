//! Cloud registration (FPFH + RANSAC, then ICP, measured by Open3D's fitness
//! and inlier RMSE) on both devices: a known motion recovered through
//! partial overlap, noise and outliers; a single plane refused by the gate;
//! too few points refused with the reason; and the real scan pair in
//! `../shared` registered from the identity to its ground truth.

use glam::{DQuat, DVec3};

mod common;

use omnisplat::align::gate::{decide, Decision, GateParams, Quality};
use omnisplat::align::register::{register_clouds, RegisterParams, Registration};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::synth::rng::{hash3, normal, unit};

/// The street corner of `synth::street_corner`, 20 m × 12 m, ~7 cm apart.
fn street(seed: u64) -> Vec<DVec3> {
    omnisplat::synth::street_corner::street_corner(seed, 20.0, 12.0, 200.0)
}

fn truth() -> Se3 {
    Se3::new(
        DQuat::from_euler(glam::EulerRot::ZYX, 0.35, 0.02, -0.03),
        DVec3::new(1.2, -0.8, 0.1),
    )
}

fn errors(estimate: &Se3, truth: &Se3) -> (f64, f64) {
    let e = estimate.inverse() * *truth;
    (
        e.translation.length(),
        e.rotation.angle_between(DQuat::IDENTITY).to_degrees(),
    )
}

fn icp_quality(r: &Registration) -> Option<Quality> {
    r.icp.as_ref().ok().map(|(s, refined)| Quality {
        degenerate_directions: refined.degenerate_directions,
        ..s.evaluation.quality()
    })
}

#[test]
fn recovers_a_known_motion_through_partial_overlap_noise_and_outliers() {
    let target = street(1);
    let t = truth();
    let inv = t.inverse();
    // The source sees 70 % of the street (x < 14), 1 cm noise, 5 % clutter.
    let mut source: Vec<DVec3> = street(2)
        .into_iter()
        .filter(|p| p.x < 14.0)
        .enumerate()
        .map(|(i, p)| {
            let e = DVec3::new(
                normal(hash3(5, i as u64, 0)),
                normal(hash3(5, i as u64, 1)),
                normal(hash3(5, i as u64, 2)),
            ) * 0.01;
            inv.transform_point(p + e)
        })
        .collect();
    let clutter = source.len() / 20;
    for i in 0..clutter as u64 {
        source.push(DVec3::new(
            unit(hash3(6, i, 0)) * 20.0,
            unit(hash3(6, i, 1)) * 12.0,
            unit(hash3(6, i, 2)) * 6.0,
        ));
    }
    let mut params = RegisterParams {
        // The two samplings of the street are independent, ~7 cm apart.
        eval_distance_m: 0.15,
        ..Default::default()
    };
    params.refine.distances_m = vec![0.5, 0.2, 0.05];
    params.icp_voxel_m = 0.05;
    for compute in common::all_devices("recovers_a_known_motion_through_partial_overlap") {
        let r = register_clouds(&compute, &source, &target, &params).unwrap();
        let (global, report) = r.global.clone().expect("global ran").unwrap();
        let (gt, gr) = errors(&global.transform, &t);
        eprintln!(
            "{}: global {gt:.4} m {gr:.3} deg, {} matches, RANSAC {} inliers in {} hypotheses",
            compute.device_name(),
            report.matches,
            report.ransac.inliers,
            report.ransac.hypotheses
        );
        // RANSAC alone lands within its inlier distance (1.5 voxels).
        assert!(gt < 0.3 && gr < 2.0, "global {gt} m {gr} deg: {report:?}");
        let (icp, refined) = r.icp.clone().unwrap();
        let (it, ir) = errors(&icp.transform, &t);
        eprintln!("  icp {it:.4} m {ir:.4} deg, {:?}", icp.evaluation);
        assert!(it < 0.005 && ir < 0.05, "icp {it} m {ir} deg: {refined:?}");
        // Fitness counts the clutter as unmatched: at most 1/1.05 of the source.
        assert!(
            icp.evaluation.fitness > 0.85 && icp.evaluation.fitness < 0.96,
            "{:?}",
            icp.evaluation
        );
        // The RMSE is the two samplings' spacing, not the registration's error.
        assert!(icp.evaluation.inlier_rmse_m < 0.09, "{:?}", icp.evaluation);
        assert!(icp.evaluation.fitness > r.initial.fitness);
        let (d, _) = decide(&GateParams::default(), icp_quality(&r), None, None);
        assert_eq!(d, Decision::Icp);
    }
}

#[test]
fn a_single_plane_is_not_trusted_and_tiny_clouds_are_refused() {
    // Dense enough that every point has a normal (point-to-plane throughout).
    let plane: Vec<DVec3> = (0..20000u64)
        .map(|i| {
            DVec3::new(
                unit(hash3(8, i, 0)) * 10.0,
                unit(hash3(8, i, 1)) * 10.0,
                0.0,
            )
        })
        .collect();
    let moved: Vec<DVec3> = plane
        .iter()
        .map(|p| *p + DVec3::new(0.3, 0.2, 0.05))
        .collect();
    let r = register_clouds(&Compute::Cpu, &moved, &plane, &RegisterParams::default()).unwrap();
    let q = icp_quality(&r).expect("ICP runs on a plane");
    assert!(q.degenerate_directions >= 3, "{q:?}");
    let (d, why) = decide(&GateParams::default(), Some(q), None, None);
    assert_eq!(d, Decision::Vanilla, "{why}");
    assert!(why.contains("degenerate"), "{why}");

    let e = register_clouds(
        &Compute::Cpu,
        &plane[..5],
        &plane,
        &RegisterParams::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("at least 10 source points"), "{e}");
    let mut bad = plane.clone();
    bad[7].x = f64::NAN;
    let e = register_clouds(&Compute::Cpu, &bad, &plane, &RegisterParams::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("source point 7"), "{e}");
}

/// The real scan pair: FPFH + RANSAC + ICP from the identity.
#[test]
fn real_scan_pair_registers_from_the_identity() {
    let Some((source, target, truth)) =
        common::real_lidar_pair("real_scan_pair_registers_from_the_identity")
    else {
        return;
    };
    let params = omnisplat::align::register::RegisterParams::scan_to_scan();
    // The CPU path only: the kernels' GPU agreement is the conformance
    // suite's, and FPFH of the full pair takes minutes on lavapipe.
    {
        let compute = Compute::Cpu;
        let r = register_clouds(&compute, &source, &target, &params).unwrap();
        let (global, report) = r.global.clone().unwrap().unwrap();
        let (gt, gr) = errors(&global.transform, &truth);
        let (icp, _) = r.icp.clone().unwrap();
        let (it, ir) = errors(&icp.transform, &truth);
        eprintln!(
            "{}: global {gt:.4} m {gr:.3} deg ({} matches, {} inliers); icp {it:.4} m {ir:.4} deg, {:?}",
            compute.device_name(),
            report.matches,
            report.ransac.inliers,
            icp.evaluation
        );
        // Measured: global 3.7 cm 0.22 deg, ICP 1.6 mm 0.236 deg (Open3D's
        // point-to-plane ICP from its own RANSAC: 1.7 cm, 0.19 deg).
        assert!(gt < 0.375 && gr < 3.0, "global {gt} m {gr} deg");
        assert!(it < 0.01 && ir < 0.3, "icp {it} m {ir} deg");
        assert!(icp.evaluation.fitness > 0.8, "{:?}", icp.evaluation);
    }
}

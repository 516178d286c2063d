//! FPFH features and descriptor matching (`kernels::fpfh`,
//! `kernels::fpfh_match`) on both paths: normals face the viewpoint,
//! descriptors survive a rigid motion of the cloud, matching a moved copy
//! finds the true correspondences, and on the real scan pair (when present)
//! mutual matches are ground-truth inliers far above chance. That the GPU
//! equals the CPU reference is the conformance suite's (`kernels-spec/fpfh*.toml`).

mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::kernels::fpfh::cases::scene;
use omnisplat::kernels::fpfh::{compute_features, estimate_normals, Features, FpfhParams};
use omnisplat::kernels::fpfh_match::{match_features, nearest, NONE};
use omnisplat::Error;

/// The test scene's features at these radii (0.1 m point spacing).
fn params(viewpoint: [f32; 3]) -> FpfhParams {
    FpfhParams {
        normal_radius: 0.25,
        normal_max_nn: 30,
        feature_radius: 0.5,
        feature_max_nn: 100,
        viewpoint,
    }
}

fn moved(points: &[[f32; 3]], t: &Se3) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| {
            let q = t.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect()
}

fn motion() -> Se3 {
    Se3::new(
        DQuat::from_rotation_z(0.7) * DQuat::from_rotation_x(0.2),
        DVec3::new(3.0, -1.5, 0.4),
    )
}

fn l1(a: &[f32; 33], b: &[f32; 33]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum()
}

#[test]
fn normals_of_a_plane_face_the_viewpoint_and_isolated_points_have_none() {
    // A 2 m square at z = 1 (5 cm spacing, up to 5 mm of noise), and one
    // point far from it.
    let mut points: Vec<[f32; 3]> = (0..1600u32)
        .map(|i| {
            let h = i.wrapping_mul(2_654_435_761) >> 8;
            let noise = (h as f32 / (1u32 << 24) as f32 - 0.5) * 0.01;
            [(i % 40) as f32 * 0.05, (i / 40) as f32 * 0.05, 1.0 + noise]
        })
        .collect();
    points.push([50.0, 50.0, 50.0]);
    for dev in common::all_devices("normals_of_a_plane") {
        for (viewpoint, sign) in [([1.0, 1.0, 5.0], 1.0), ([1.0, 1.0, -5.0], -1.0)] {
            let normals = estimate_normals(&dev, &points, 0.3, 30, viewpoint).unwrap();
            let (plane, lone) = normals.split_at(points.len() - 1);
            assert_eq!(lone, [None], "{}", dev.device_name());
            for n in plane {
                let n = n.expect("every plane point has neighbours");
                assert!(n[2] * sign > 0.99, "{n:?} on {}", dev.device_name());
            }
        }
    }
}

#[test]
fn features_are_invariant_to_a_rigid_motion_of_the_cloud() {
    let points = scene(3000, 11, 0.003);
    let t = motion();
    let view = [2.1f32, 1.7, 8.3];
    let v = t.transform_point(DVec3::new(view[0] as f64, view[1] as f64, view[2] as f64));
    let other = moved(&points, &t);
    for dev in common::all_devices("features_are_invariant_to_a_rigid_motion") {
        let a = compute_features(&dev, &points, &params(view)).unwrap();
        let b =
            compute_features(&dev, &other, &params([v.x as f32, v.y as f32, v.z as f32])).unwrap();
        let valid = a.valid.iter().filter(|&&x| x).count();
        assert!(valid > points.len() * 9 / 10, "{valid} valid");
        let mut off = 0;
        let mut total = 0.0;
        for i in 0..points.len() {
            assert_eq!(a.valid[i], b.valid[i], "point {i}");
            let d = l1(&a.descriptors[i], &b.descriptors[i]);
            total += d as f64;
            // A descriptor's mass is 600; a vote that rounding (of the moved
            // f32 coordinates, of the device's f32 normals) moves across a
            // bin edge costs 2 * 100 / pairs. A frame or weight that is not
            // invariant costs tens on every point.
            off += (d > 1.0) as usize;
        }
        let mean = total / points.len() as f64;
        eprintln!(
            "{}: {valid} valid, mean L1 change {mean:.4}, {off} of {} over 1.0",
            dev.device_name(),
            points.len()
        );
        // Measured: mean 0.0001 and no point over 1.0 on the CPU, 0.09 and
        // 74 (2.5 %) on llvmpipe.
        assert!(
            mean < 0.5 && off * 20 <= points.len(),
            "mean {mean}, {off} off"
        );
    }
}

#[test]
fn matching_a_moved_copy_finds_the_true_correspondences() {
    let points = scene(3000, 5, 0.003);
    let t = motion();
    let other = moved(&points, &t);
    // Shuffle the copy so "the same index" is not an accident of order.
    let perm: Vec<usize> = (0..points.len())
        .map(|i| (i * 7919) % points.len())
        .collect();
    let shuffled: Vec<[f32; 3]> = perm.iter().map(|&i| other[i]).collect();
    let view = t.transform_point(DVec3::new(2.1, 1.7, 8.3));
    for dev in common::all_devices("matching_a_moved_copy") {
        let a = compute_features(&dev, &points, &params([2.1, 1.7, 8.3])).unwrap();
        let b = compute_features(
            &dev,
            &shuffled,
            &params([view.x as f32, view.y as f32, view.z as f32]),
        )
        .unwrap();
        for mutual in [false, true] {
            let pairs = match_features(&dev, &a.descriptors, &b.descriptors, mutual).unwrap();
            let right = pairs
                .iter()
                .filter(|&&(i, j)| perm[j as usize] == i as usize)
                .count();
            eprintln!(
                "{} mutual {mutual}: {} pairs, {right} true",
                dev.device_name(),
                pairs.len()
            );
            // Measured: all 3,000 on the CPU, 2,943 (98 %) on llvmpipe.
            assert!(right * 10 >= pairs.len() * 9, "{right} of {}", pairs.len());
            assert!(pairs.len() * 2 >= points.len(), "{} pairs", pairs.len());
        }
    }
}

#[test]
fn zero_descriptors_never_match_and_ties_go_to_the_lower_index() {
    let mut d = [0.0f32; 33];
    d[5] = 100.0;
    d[16] = 100.0;
    d[27] = 100.0;
    let mut e = d;
    e[5] = 90.0;
    e[6] = 10.0;
    let zero = [0.0f32; 33];
    let source = vec![zero, d, e];
    // Targets: a zero row, two copies of d (a tie), e.
    let target = vec![zero, d, d, e];
    for dev in common::all_devices("zero_descriptors_never_match") {
        let near = nearest(&dev, &source, &target).unwrap();
        assert_eq!(near[0].0, NONE);
        assert_eq!((near[1].0, near[1].1), (1, 0.0));
        assert_eq!(near[2].0, 3);
        assert_eq!(
            match_features(&dev, &source, &target, false).unwrap(),
            vec![(1, 1), (2, 3)]
        );
        // Target 1's nearest source is 1 and target 3's is 2: both mutual.
        assert_eq!(
            match_features(&dev, &source, &target, true).unwrap(),
            vec![(1, 1), (2, 3)]
        );
        assert!(match_features(&dev, &source, &[], true).unwrap().is_empty());
        assert!(match_features(&dev, &[], &target, true).unwrap().is_empty());
    }
}

#[test]
fn bad_input_is_a_clear_error() {
    let points = scene(200, 1, 0.003);
    let mut bad = points.clone();
    bad[17] = [f32::NAN, 0.0, 0.0];
    for dev in common::all_devices("fpfh_bad_input") {
        let p = params([0.0; 3]);
        let err = compute_features(&dev, &bad, &p).unwrap_err();
        assert!(
            matches!(err, Error::InvalidArgument(_)) && err.to_string().contains("point 17"),
            "{err}"
        );
        for (wrong, what) in [
            (
                FpfhParams {
                    feature_max_nn: 0,
                    ..p
                },
                "max_nn",
            ),
            (
                FpfhParams {
                    normal_max_nn: 129,
                    ..p
                },
                "max_nn",
            ),
            (
                FpfhParams {
                    normal_radius: 0.0,
                    ..p
                },
                "radius",
            ),
            (
                FpfhParams {
                    feature_radius: f32::INFINITY,
                    ..p
                },
                "radius",
            ),
            (
                FpfhParams {
                    viewpoint: [0.0, f32::NAN, 0.0],
                    ..p
                },
                "viewpoint",
            ),
        ] {
            let err = compute_features(&dev, &points, &wrong).unwrap_err();
            assert!(err.to_string().contains(what), "{err}");
        }
        let err = estimate_normals(&dev, &points, -1.0, 30, [0.0; 3]).unwrap_err();
        assert!(err.to_string().contains("radius"), "{err}");
        let mut d = [[1.0f32; 33]; 3];
        d[2][4] = f32::INFINITY;
        let err = match_features(&dev, &d, &d[..2], true).unwrap_err();
        assert!(err.to_string().contains("source descriptor 2"), "{err}");
        d[2][4] = 1e16;
        let err = match_features(&dev, &d[..2], &d, false).unwrap_err();
        assert!(err.to_string().contains("target descriptor 2"), "{err}");
        // No points is no features, not an error.
        let none = compute_features(&dev, &[], &p).unwrap();
        assert_eq!(
            none,
            Features {
                normals: vec![],
                descriptors: vec![],
                valid: vec![]
            }
        );
    }
}

#[test]
fn features_and_matches_are_deterministic() {
    let points = scene(1500, 9, 0.003);
    for dev in common::all_devices("fpfh_deterministic") {
        let a = compute_features(&dev, &points, &params([2.1, 1.7, 8.3])).unwrap();
        let b = compute_features(&dev, &points, &params([2.1, 1.7, 8.3])).unwrap();
        assert_eq!(a, b, "{}", dev.device_name());
        let m1 = match_features(&dev, &a.descriptors, &b.descriptors[..700], true).unwrap();
        let m2 = match_features(&dev, &a.descriptors, &b.descriptors[..700], true).unwrap();
        assert_eq!(m1, m2);
    }
}

/// The real scan pair (when present): after downsampling, the mutual FPFH
/// matches of source onto target; the share that are inliers of the
/// ground-truth transform (within 1.5 voxels, Open3D's RANSAC distance)
/// against the share a random pairing would have.
#[test]
fn real_pair_mutual_matches_are_ground_truth_inliers_far_above_chance() {
    let Some((source, target, truth)) = common::real_lidar_pair(
        "real_pair_mutual_matches_are_ground_truth_inliers_far_above_chance",
    ) else {
        return;
    };
    let voxel = 0.5;
    let source = omnisplat::lidar::voxel_map::voxel_downsample(&source, voxel);
    let target = omnisplat::lidar::voxel_map::voxel_downsample(&target, voxel);
    let f32s =
        |v: &[DVec3]| -> Vec<[f32; 3]> { v.iter().map(|p| p.as_vec3().to_array()).collect() };
    let (s32, t32) = (f32s(&source), f32s(&target));
    let params = FpfhParams::for_voxel(voxel as f32);
    let dev = Compute::Cpu;
    let (fs, ft) = (
        compute_features(&dev, &s32, &params).unwrap(),
        compute_features(&dev, &t32, &params).unwrap(),
    );
    let pairs = match_features(&dev, &fs.descriptors, &ft.descriptors, true).unwrap();
    let threshold = 1.5 * voxel;
    let inlier =
        |i: usize, j: usize| (truth.transform_point(source[i]) - target[j]).length() <= threshold;
    let inliers = pairs
        .iter()
        .filter(|&&(i, j)| inlier(i as usize, j as usize))
        .count();
    // Chance: the share of (source, target) pairs within the threshold.
    let tree = omnisplat::geometry::kdtree::KdTree::new(&t32);
    let close: u64 = source
        .iter()
        .map(|&p| {
            let q = truth.transform_point(p).as_vec3().to_array();
            tree.knn_within(q, 0, threshold as f32).1 as u64
        })
        .sum();
    let chance = close as f64 / (source.len() as f64 * target.len() as f64);
    let share = inliers as f64 / pairs.len().max(1) as f64;
    eprintln!(
        "real pair at {voxel} m: {} / {} points, {} / {} valid descriptors, {} mutual matches, {inliers} ground-truth inliers ({:.1} %), chance {:.3} %",
        source.len(),
        target.len(),
        fs.valid.iter().filter(|&&v| v).count(),
        ft.valid.iter().filter(|&&v| v).count(),
        pairs.len(),
        100.0 * share,
        100.0 * chance
    );
    assert!(pairs.len() >= 100, "{} mutual matches", pairs.len());
    // Measured: 507 mutual matches, 50.1 % inliers, chance 0.22 %.
    assert!(
        share > 50.0 * chance && share > 0.25,
        "inlier share {share}, chance {chance}"
    );
}

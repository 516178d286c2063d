//! LiDAR depth supervision (issue 16 item 3) on a tiny scene: coloured
//! Gaussians on a sphere of radius 2 seen by eight 64×32 panoramas near its
//! centre, and "LiDAR" points sampled densely on that sphere. Training
//! starts from the truth with every mean moved along its ray by up to ±25 %
//! (the depth the photometric loss barely sees from a few centimetres of
//! baseline). With the depth loss the held-out expected depth must end
//! closer to the truth's by at least 30 % without losing PSNR; the loss
//! must run alike on the GPU; and bad requests must be refused clearly.

mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::splat::depth::{score_depth, sparse_depth, SparseDepthParams};
use omnisplat::splat::eval::render_output;
use omnisplat::splat::train::{DepthParams, TrainParams, Trainer};
use omnisplat::splat::types::{pose_f32, SH_REST};
use omnisplat::splat::{Camera, Gaussians, Model, View};

const H: u32 = 32;
const RIGS: usize = 8;
const N: usize = 60;
/// The spatial scale the means' learning rate is multiplied by: Adam moves
/// a mean at most about its rate a step, so 300 steps at the default
/// scale of a 2 m scene (3e-4) could not undo a 25 % depth error at all.
const SPATIAL: f32 = 10.0;

fn truth() -> Gaussians {
    let mut g = Gaussians::default();
    for i in 0..N {
        let a = i as f32 * 2.399_963;
        let z = 0.85 - 1.7 * (i as f32 + 0.5) / N as f32;
        let r = (1.0 - z * z).sqrt();
        g.means
            .push([2.0 * r * a.cos(), 2.0 * z, 2.0 * r * a.sin()]);
        g.log_scales.push([-1.2, -1.25, -1.3]);
        g.quats.push([1.0, 0.1 * (i % 3) as f32, 0.0, 0.05]);
        g.opacity_logits.push(3.0);
        let c = [(i % 3) as f32, ((i + 1) % 3) as f32, ((i + 2) % 3) as f32];
        g.sh_dc.push(c.map(|v| (v * 0.4 + 0.1 - 0.5) / 0.282_094_8));
        g.sh_rest.extend(std::iter::repeat_n(0.0, SH_REST));
    }
    g
}

/// 6,000 points on the sphere the truth lies on (a spacing of about 9 cm).
fn lidar() -> Vec<[f32; 3]> {
    let n = 6000;
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399_963;
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            [2.0 * r * a.cos(), 2.0 * z, 2.0 * r * a.sin()].map(|v| v as f32)
        })
        .collect()
}

fn rig_pose(k: usize) -> Se3 {
    let a = k as f64 / RIGS as f64 * std::f64::consts::TAU;
    let rotation = DQuat::from_rotation_y(a) * DQuat::from_rotation_x(0.1 * (k % 3) as f64);
    let centre = DVec3::new(0.3 * a.cos(), 0.05 * (k % 2) as f64, 0.3 * a.sin());
    Se3::new(rotation, -(rotation * centre))
}

fn model(g: Gaussians) -> Model {
    Model {
        sh_degree: 0,
        gaussians: g,
    }
}

/// The views: the truth's panoramas, each with its sparse LiDAR target and
/// the truth's own expected depth (where it is at least half opaque) as
/// ground truth.
fn views() -> Vec<View> {
    let truth = model(truth());
    let points = lidar();
    (0..RIGS)
        .map(|k| {
            let (rotation, translation) = pose_f32(&rig_pose(k));
            let camera = Camera::equirect(H, rotation, translation);
            let mut v = View {
                name: format!("{k:06}.png"),
                camera,
                image: Vec::new(),
                group: k,
                depth: None,
                truth_depth: None,
            };
            let out = render_output(&Compute::Cpu, &truth, &v, [0.0; 3]).unwrap();
            v.truth_depth = Some(
                out.depth
                    .iter()
                    .zip(&out.final_transmittance)
                    .map(|(&d, &t)| if t <= 0.5 { d / (1.0 - t) } else { 0.0 })
                    .collect(),
            );
            v.image = out.image;
            v.depth = Some(sparse_depth(
                &points,
                &camera,
                0.09,
                &SparseDepthParams::default(),
            ));
            v
        })
        .collect()
}

/// The truth with each mean moved along its ray from the scene's centre
/// by a factor in [0.75, 1.25], grey.
fn start() -> Model {
    let mut g = truth();
    for (i, m) in g.means.iter_mut().enumerate() {
        let f = 1.0 + 0.25 * ((i as f32 * 1.7).sin());
        *m = m.map(|x| x * f);
    }
    g.sh_dc.iter_mut().for_each(|c| *c = [0.0; 3]);
    model(g)
}

/// The depth loss this scene trains with: weight 10 to 2 (0.5 to 0.05
/// lowered its error by only 10 % in 300 iterations, 2 to 0.2 by 31 %: the
/// photometric gradient of 60 opaque splats outweighs a weak one).
fn toy_depth() -> DepthParams {
    DepthParams {
        weight: 10.0,
        final_weight: 2.0,
        ..Default::default()
    }
}

fn params(iterations: u32, depth: Option<DepthParams>) -> TrainParams {
    TrainParams {
        iterations,
        sh_degree: 0,
        log_every: 10,
        densify: None,
        depth,
        ..Default::default()
    }
}

/// (training views, the held-out one).
fn held_out() -> (Vec<usize>, usize) {
    ((1..RIGS).collect(), 0)
}

/// (held-out PSNR, held-out depth AbsRel, the trainer's last depth_rel).
fn train(compute: &Compute, views: &[View], depth: Option<DepthParams>) -> (f64, f64, f64) {
    let (train, test) = held_out();
    let mut t = Trainer::new(compute, views, train, start(), params(300, depth), SPATIAL).unwrap();
    let mut last = f64::NAN;
    for _ in 0..300 {
        if let Some(row) = t.step().unwrap() {
            assert!(row.loss.is_finite());
            last = row.depth_rel;
        }
    }
    let m = t.model().unwrap();
    let v = &views[test];
    let out = render_output(&Compute::Cpu, &m, v, [0.0; 3]).unwrap();
    let psnr = omnisplat::splat::metrics::psnr(&out.image, &v.image);
    let d = score_depth(
        &out.depth,
        &out.final_transmittance,
        v.truth_depth.as_ref().unwrap(),
    );
    assert!(
        d.coverage > 0.5,
        "the model covers {} of the truth",
        d.coverage
    );
    (psnr, d.abs_rel, last)
}

#[test]
fn lidar_targets_cover_the_panoramas_at_the_spheres_depth() {
    for v in views() {
        let t = v.depth.as_ref().unwrap();
        let share = t.count as f64 / v.camera.pixels() as f64;
        assert!(share > 0.5, "{}: {share}", v.name);
        // Every target is a distance to the sphere from near its centre.
        assert!(t
            .values
            .iter()
            .filter(|&&z| z > 0.0)
            .all(|&z| (1.6..2.4).contains(&z)));
    }
}

#[test]
fn depth_supervision_lowers_the_depth_error_without_losing_psnr() {
    let views = views();
    let (psnr0, err0, rel0) = train(&Compute::Cpu, &views, None);
    let (psnr1, err1, rel1) = train(&Compute::Cpu, &views, Some(toy_depth()));
    println!("held-out: without depth {psnr0:.2} dB AbsRel {err0:.4}; with {psnr1:.2} dB AbsRel {err1:.4} (LiDAR residual {rel1:.4})");
    assert!(rel0.is_nan() && rel1.is_finite());
    assert!(
        err1 <= 0.7 * err0,
        "AbsRel {err1} with depth vs {err0} without"
    );
    assert!(
        psnr1 >= psnr0 - 0.1,
        "PSNR {psnr1} with depth vs {psnr0} without"
    );
}

#[test]
fn the_gpu_trains_with_depth_as_the_cpu_does() {
    let Some(gpu) = common::gpu_or_skip("depth training") else {
        return;
    };
    let views = views();
    let (train, _) = held_out();
    let run = |c: &Compute| {
        let mut t = Trainer::new(
            c,
            &views,
            train.clone(),
            start(),
            params(20, Some(toy_depth())),
            SPATIAL,
        )
        .unwrap();
        let mut rows = Vec::new();
        for _ in 0..20 {
            rows.extend(t.step().unwrap());
        }
        (rows, t.model().unwrap())
    };
    let (rc, mc) = run(&Compute::Cpu);
    let (rg, mg) = run(&gpu);
    for (a, b) in rc.iter().zip(&rg) {
        assert!(
            (a.depth_loss - b.depth_loss).abs() <= 1e-3 * a.depth_loss + 1e-7,
            "{a:?} vs {b:?}"
        );
        assert!(
            (a.depth_rel - b.depth_rel).abs() <= 1e-3 * a.depth_rel,
            "{a:?} vs {b:?}"
        );
    }
    let worst = mc
        .gaussians
        .means
        .iter()
        .zip(&mg.gaussians.means)
        .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
        .fold(0.0f32, f32::max);
    assert!(worst < 2e-3, "means differ by {worst}");
}

#[test]
fn depth_without_targets_is_refused() {
    let mut views = views();
    for v in &mut views {
        v.depth = None;
    }
    let err = Trainer::new(
        &Compute::Cpu,
        &views,
        (1..RIGS).collect(),
        start(),
        params(10, Some(DepthParams::default())),
        2.0,
    )
    .err()
    .expect("refused");
    assert!(
        err.to_string()
            .contains("no training view has a LiDAR depth target"),
        "{err}"
    );
    let bad = DepthParams {
        huber: 0.0,
        ..Default::default()
    };
    let views = self::views();
    let err = Trainer::new(
        &Compute::Cpu,
        &views,
        vec![1],
        start(),
        params(10, Some(bad)),
        2.0,
    )
    .err()
    .expect("refused");
    assert!(err.to_string().contains("Huber"), "{err}");
}

/// A dataset folder's LiDAR: points with a NaN coordinate are skipped and
/// counted; a folder without `depth.json`, or whose index names no LiDAR,
/// is refused naming the file.
#[test]
fn lidar_files_are_read_with_skips_counted_and_missing_ones_named() {
    use omnisplat::io::pointcloud::{write_scan, PointCloud, ScanFormat};
    use omnisplat::splat::depth::{DepthIndex, LidarPoints, DEPTH_FILE, LIDAR_POINTS_FILE};
    use omnisplat::splat::Dataset;
    let tmp = tempfile::tempdir().unwrap();
    let mut data = Dataset {
        root: tmp.path().to_path_buf(),
        views: views(),
        points: Vec::new(),
        colours: Vec::new(),
    };
    let err = data
        .attach_lidar_depth(&SparseDepthParams::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains(DEPTH_FILE) && err.contains("missing"), "{err}");
    std::fs::write(
        tmp.path().join(DEPTH_FILE),
        DepthIndex::new(2.0, None, false).to_json(),
    )
    .unwrap();
    let err = data
        .attach_lidar_depth(&SparseDepthParams::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("no lidar points"), "{err}");
    let mut points = lidar();
    points[10] = [f32::NAN, 0.0, 1.0];
    points[20] = [0.0, f32::INFINITY, 1.0];
    let cloud = PointCloud {
        points,
        intensity: None,
        time_offset_ns: None,
        rgb: None,
    };
    write_scan(&tmp.path().join(LIDAR_POINTS_FILE), &cloud, ScanFormat::Ply).unwrap();
    let lidar = LidarPoints {
        points: LIDAR_POINTS_FILE.into(),
        point_spacing: 0.09,
        points_count: 6000,
    };
    std::fs::write(
        tmp.path().join(DEPTH_FILE),
        DepthIndex::new(2.0, Some(lidar), false).to_json(),
    )
    .unwrap();
    let s = data
        .attach_lidar_depth(&SparseDepthParams::default())
        .unwrap();
    assert_eq!((s.points, s.skipped), (5998, 2));
    assert_eq!(s.metres_per_unit, 2.0);
    assert!(data
        .views
        .iter()
        .all(|v| v.depth.as_ref().unwrap().count > 0));
    // A corrupt index is named too.
    std::fs::write(tmp.path().join(DEPTH_FILE), b"{ not json").unwrap();
    let err = data
        .attach_lidar_depth(&SparseDepthParams::default())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(DEPTH_FILE) && err.contains("not a depth index"),
        "{err}"
    );
}

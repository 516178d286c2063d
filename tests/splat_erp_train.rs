//! Training on the panoramas themselves (`--camera erp`, issue 16 item 2)
//! on a tiny scene: a known set of coloured Gaussians rendered by our own
//! rasterizer into 64×32 panoramas at eight rig poses, written as a fused
//! dataset folder has it (the six 16² cube faces of each rig as a COLMAP
//! model, the panoramas beside them with `panoramas.json`), then trained
//! from a perturbed start. Training on the panoramas must lower the loss and
//! raise the held-out PSNR (a wrong latitude scale or pose convention would
//! not), GPU and CPU must agree, a nadir crop must render exactly the top
//! rows of the whole panorama, and the CLI must train on either camera and
//! score both on the same held-out panoramas.

mod common;

use std::path::Path;

use glam::{DQuat, DVec3};
use omnisplat::geometry::cubemap::Face;
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::io::colmap::{self, CameraModel as ColmapModel};
use omnisplat::io::image::save_png;
use omnisplat::splat::erp_dataset::{self, Panorama, Panoramas};
use omnisplat::splat::eval::{render, to_packed};
use omnisplat::splat::train::TrainParams;
use omnisplat::splat::types::{pose_f32, SH_REST};
use omnisplat::splat::{Camera, CameraModel, Dataset, Gaussians, Model, Split, View};

/// Panorama height (width twice that) and cube-face size.
const H: u32 = 32;
const FACE: u32 = 16;
const RIGS: usize = 8;

/// 40 coloured Gaussians on a sphere of radius 2 about the origin, where
/// the rigs stand: every panorama sees them all around, across its seam
/// and above and below its horizon.
fn truth() -> Gaussians {
    let n = 40;
    let mut g = Gaussians::default();
    for i in 0..n {
        let a = i as f32 * 2.399_963;
        let z = 0.8 - 1.6 * (i as f32 + 0.5) / n as f32;
        let r = (1.0 - z * z).sqrt();
        g.means
            .push([2.0 * r * a.cos(), 2.0 * z, 2.0 * r * a.sin()]);
        g.log_scales.push([-1.1, -1.2 - 0.01 * i as f32, -1.3]);
        g.quats.push([1.0, 0.1 * (i % 3) as f32, 0.0, 0.05]);
        g.opacity_logits.push(2.0);
        let c = [(i % 3) as f32, ((i + 1) % 3) as f32, ((i + 2) % 3) as f32];
        g.sh_dc.push(c.map(|v| (v * 0.4 + 0.1 - 0.5) / 0.282_094_8));
        g.sh_rest.extend(std::iter::repeat_n(0.0, SH_REST));
    }
    g
}

/// `pano_from_world` of rig `k`: near the centre, turned about the
/// vertical (y, down) axis and tilted a little, so the poses matter.
fn rig_pose(k: usize) -> Se3 {
    let a = k as f64 / RIGS as f64 * std::f64::consts::TAU;
    let rotation = DQuat::from_rotation_y(a) * DQuat::from_rotation_x(0.1 * (k % 3) as f64);
    let centre = DVec3::new(0.6 * a.cos(), 0.1 * (k % 2) as f64, 0.6 * a.sin());
    Se3::new(rotation, -(rotation * centre))
}

fn erp_camera(pose: &Se3, height: u32) -> Camera {
    let (rotation, translation) = pose_f32(pose);
    Camera::equirect(height, rotation, translation)
}

fn model() -> Model {
    Model {
        sh_degree: 0,
        gaussians: truth(),
    }
}

fn view(camera: Camera) -> View {
    View {
        name: String::new(),
        camera,
        image: Vec::new(),
        group: 0,
        depth: None,
        truth_depth: None,
    }
}

/// The dataset folder: panoramas and cube faces rendered from the truth,
/// points3D = the truth's means pushed off by up to 8 cm, grey.
fn write_dataset(dir: &Path) {
    let truth = model();
    let mut colmap_model = colmap::Model::default();
    let half = FACE as f64 / 2.0;
    colmap_model.cameras.insert(
        1,
        colmap::Camera {
            id: 1,
            model: ColmapModel::Pinhole,
            width: FACE as u64,
            height: FACE as u64,
            params: vec![half, half, half, half],
        },
    );
    std::fs::create_dir_all(dir.join("images")).unwrap();
    std::fs::create_dir_all(dir.join("panoramas")).unwrap();
    let mut frames = Vec::new();
    for k in 0..RIGS {
        let pose = rig_pose(k);
        let cam = erp_camera(&pose, H);
        let img = render(&Compute::Cpu, &truth, &view(cam), [0.0; 3]).unwrap();
        let name = format!("{k:06}.png");
        save_png(
            &dir.join("panoramas").join(&name),
            &to_packed(&img, 2 * H, H),
        )
        .unwrap();
        frames.push(Panorama {
            name,
            frame: k as u64,
            timestamp_ns: Some(k as i64 * 100_000_000),
            width: 2 * H,
            height: H,
            cam_from_world: pose,
        });
        // The six faces, posed as the sfm export poses them.
        for face in Face::ALL {
            let face_from_pano = Se3::from_mat3(face.rotation_pano_face().transpose(), DVec3::ZERO);
            let face_pose = face_from_pano * pose;
            let (rotation, translation) = pose_f32(&face_pose);
            let camera = Camera {
                width: FACE,
                height: FACE,
                fx: half as f32,
                fy: half as f32,
                cx: half as f32,
                cy: half as f32,
                rotation,
                translation,
                model: CameraModel::Pinhole,
            };
            let img = render(&Compute::Cpu, &truth, &view(camera), [0.0; 3]).unwrap();
            let name = format!("{k:06}_{}.png", face.letter());
            save_png(
                &dir.join("images").join(&name),
                &to_packed(&img, FACE, FACE),
            )
            .unwrap();
            let id = colmap_model.images.len() as u32 + 1;
            colmap_model.images.insert(
                id,
                colmap::Image {
                    id,
                    camera_id: 1,
                    name,
                    cam_from_world: face_pose,
                    points2d: Vec::new(),
                },
            );
        }
    }
    std::fs::write(
        dir.join(erp_dataset::PANORAMAS_FILE),
        Panoramas::new(frames).to_json(),
    )
    .unwrap();
    for p in common::jittered_points(&truth.gaussians.means) {
        colmap_model.points.insert(p.id, p);
    }
    let sparse = dir.join("sparse").join("0");
    std::fs::create_dir_all(&sparse).unwrap();
    colmap::write_binary(&sparse, &colmap_model).unwrap();
}

fn params(iterations: u32) -> TrainParams {
    TrainParams {
        iterations,
        sh_degree: 0,
        log_every: 10,
        // Densification would split and clone at iteration 500, 600, ...
        // and leave the last model mid-way.
        densify: None,
        ..Default::default()
    }
}

/// The start: the truth moved off by up to 8 cm (the dataset's points),
/// grey, half transparent and 35 % too large. (The points' own kNN scales
/// are a metre here, three times the truth's, since 40 points spread over
/// a 2 m sphere; untangling that takes densification, which this test of
/// the camera's gradients leaves out.)
fn start(data: &Dataset) -> Model {
    let mut g = truth();
    for (m, p) in g.means.iter_mut().zip(&data.points) {
        *m = *p;
    }
    for s in &mut g.log_scales {
        *s = s.map(|v| v + 0.3);
    }
    g.sh_dc.iter_mut().for_each(|c| *c = [0.0; 3]);
    g.opacity_logits.iter_mut().for_each(|o| *o = 0.0);
    Model {
        sh_degree: 0,
        gaussians: g,
    }
}

/// (first logged loss, last logged loss, trained model).
fn train(compute: &Compute, data: &Dataset, iterations: u32) -> (f64, f64, Model) {
    let (train, _) = data.split(Split::Keyframe8).unwrap();
    let init = start(data);
    common::train_steps(
        compute,
        &data.views,
        train,
        init,
        params(iterations),
        data.spatial_scale(),
    )
}

fn held_out_psnr(data: &Dataset, model: &Model) -> f64 {
    let (_, test) = data.split(Split::Keyframe8).unwrap();
    let views: Vec<_> = test.iter().map(|&i| &data.views[i]).collect();
    let scores =
        omnisplat::splat::eval::evaluate(&Compute::Cpu, model, &views, [0.0; 3], None, None)
            .unwrap();
    omnisplat::splat::eval::means(&scores).0
}

#[test]
fn a_nadir_crop_renders_the_top_rows_of_the_whole_panorama() {
    let truth = model();
    let pose = rig_pose(3);
    let full = erp_camera(&pose, H);
    let rows_kept = erp_dataset::rows_above_nadir(H, 45.0);
    assert_eq!(rows_kept, 24);
    let cropped = Camera::equirect_cropped(2 * H, rows_kept, full.rotation, full.translation);
    for compute in common::all_devices("nadir crop render") {
        let a = render(&compute, &truth, &view(full), [0.0; 3]).unwrap();
        let b = render(&compute, &truth, &view(cropped), [0.0; 3]).unwrap();
        assert_eq!(b.len(), (3 * 2 * H * rows_kept) as usize);
        let worst = a[..b.len()]
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        // Exactly the same pixels (up to the blending order of splats that
        // tie in depth, which the crop does not change).
        assert!(
            worst < 1e-6,
            "{}: cropped rows differ by {worst}",
            compute.gpu().is_some()
        );
        // Something is drawn in the kept rows, and a latitude scale of
        // the image's rows instead of the sphere's would move it.
        assert!(b.iter().any(|&v| v > 0.1));
    }
    // A camera cropped below nothing, or over half its width, is refused.
    let too_tall = Camera {
        height: H + 1,
        ..full
    };
    let e = omnisplat::kernels::splat_project_fwd::project(
        &Compute::Cpu,
        &truth.gaussians,
        &too_tall,
        0,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("at most half"), "{e}");
}

#[test]
fn training_on_panoramas_lowers_the_loss_and_raises_held_out_psnr() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let data = erp_dataset::load(tmp.path(), 1, 0.0).unwrap();
    assert_eq!(data.views.len(), RIGS);
    assert!(data
        .views
        .iter()
        .all(|v| v.camera.model == CameraModel::Equirect));
    // The panoramas' split holds out the keyframes the faces' split does.
    let faces = Dataset::load(tmp.path(), 1).unwrap();
    let held = |d: &Dataset| -> Vec<String> {
        let (_, test) = d.split(Split::Keyframe8).unwrap();
        let mut v: Vec<String> = test
            .iter()
            .map(|&i| d.views[i].name[..6].to_string())
            .collect();
        v.dedup();
        v
    };
    assert_eq!(held(&data), held(&faces));
    assert_eq!(held(&data), ["000000"]);

    let before = held_out_psnr(&data, &start(&data));
    let (first, last, trained) = train(&Compute::Cpu, &data, 300);
    let after = held_out_psnr(&data, &trained);
    eprintln!("ERP: loss {first:.4} -> {last:.4}; held-out PSNR {before:.2} -> {after:.2} dB");
    // Measured: loss 0.157 -> 0.055, PSNR 17.8 -> 25.2 dB.
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    assert!(after > before + 4.0, "held-out PSNR {before} -> {after}");

    if let Some(gpu) = common::gpu_or_skip("ERP trainer GPU vs CPU") {
        let (_, _, a) = train(&Compute::Cpu, &data, 20);
        let (g0, g1, g) = train(&gpu, &data, 20);
        assert!(g1 < g0, "GPU loss did not fall: {g0} -> {g1}");
        let worst = a
            .gaussians
            .means
            .iter()
            .zip(&g.gaussians.means)
            .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).abs()).fold(0.0f32, f32::max))
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-3, "GPU and CPU means differ by {worst}");
    }
}

/// Run the CLI; (success, stdout + stderr).
fn omnisplat(args: &[&str], paths: &[&Path]) -> (bool, String) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_omnisplat"));
    cmd.env("RUST_LOG", "warn").args(["--device", "cpu"]);
    let mut paths = paths.iter();
    for a in args {
        if *a == "{}" {
            cmd.arg(paths.next().unwrap());
        } else {
            cmd.arg(a);
        }
    }
    let out = cmd.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr),
    )
}

fn counts(dir: &Path) -> serde_json::Value {
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("stage.json")).unwrap()).unwrap();
    record["counts"].clone()
}

#[test]
fn cli_trains_on_either_camera_and_scores_both_on_the_held_out_panoramas() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data);
    let (erp, cube) = (tmp.path().join("erp"), tmp.path().join("cube"));
    let args = [
        "train",
        "{}",
        "--out",
        "{}",
        "--iterations",
        "40",
        "--sh-degree",
        "0",
    ];
    let (ok, text) = omnisplat(
        &[&args[..], &["--camera", "erp", "--nadir-crop-deg", "20"]].concat(),
        &[&data, &erp],
    );
    assert!(ok, "{text}");
    let c = counts(&erp);
    assert_eq!(c["camera"], "erp");
    assert_eq!(c["test_views"], 1);
    assert_eq!(c["train_views"], RIGS as u64 - 1);
    // Its own held-out views are the panoramas.
    assert_eq!(c["test_erp_psnr"], c["test_psnr"]);
    // Cropped 20° above the nadir: 64 x 28 renders.
    let render = image::open(erp.join("test/000000.png")).unwrap();
    assert_eq!((render.width(), render.height()), (64, 28));

    let (ok, text) = omnisplat(&args, &[&data, &cube]);
    assert!(ok, "{text}");
    let c = counts(&cube);
    assert_eq!(c["camera"], "pinhole");
    assert_eq!(c["test_views"], 6, "the six faces of the held-out keyframe");
    assert_eq!(c["test_erp_views"], 1);
    assert!(c["test_erp_psnr"].as_f64().unwrap() > 10.0, "{c}");
    let render = image::open(cube.join("test_erp/000000.png")).unwrap();
    assert_eq!((render.width(), render.height()), (64, 32));

    // eval --camera erp of the faces' model gives the score train recorded.
    let out = tmp.path().join("eval");
    let (ok, text) = omnisplat(
        &["eval", "{}", "{}", "--out", "{}", "--camera", "erp"],
        &[&cube, &data, &out],
    );
    assert!(ok, "{text}");
    let e = counts(&out);
    assert_eq!(e["views"], 1);
    assert!((e["psnr"].as_f64().unwrap() - c["test_erp_psnr"].as_f64().unwrap()).abs() < 1e-3);

    // Bad input: no panoramas, a crop on pinhole views, a crop of 90°.
    std::fs::remove_file(data.join(erp_dataset::PANORAMAS_FILE)).unwrap();
    let (ok, text) = omnisplat(
        &[&args[..], &["--camera", "erp"]].concat(),
        &[&data, &tmp.path().join("x")],
    );
    assert!(!ok && text.contains("panoramas.json: missing"), "{text}");
    let (ok, text) = omnisplat(
        &[&args[..], &["--nadir-crop-deg", "10"]].concat(),
        &[&data, &tmp.path().join("y")],
    );
    assert!(
        !ok && text.contains("nadir crop applies to panoramas"),
        "{text}"
    );
    assert!(!tmp.path().join("x").join("stage.json").exists());
    // Depth supervision on a folder without the LiDAR (no depth.json).
    let (ok, text) = omnisplat(
        &[&args[..], &["--depth-weight", "1"]].concat(),
        &[&data, &tmp.path().join("z")],
    );
    assert!(
        !ok && text.contains("depth.json") && text.contains("LiDAR depth supervision"),
        "{text}"
    );
    assert!(!tmp.path().join("z").join("stage.json").exists());
}

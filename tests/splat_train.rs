//! The trainer end to end on a tiny scene: a known set of coloured
//! Gaussians rendered by our own rasterizer into posed 40×32 views (a
//! COLMAP dataset written with our writer), then trained from a perturbed
//! start. Training must lower the loss and raise the held-out PSNR above
//! the start's (a sign error or a dropped gradient term would not), the
//! same seed must give the same model bit for bit, GPU and CPU must
//! agree, and the CLI's train / eval / render write what they promise.

mod common;

use std::path::Path;

use glam::{DMat3, DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::io::colmap::{self, CameraModel};
use omnisplat::io::image::save_png;
use omnisplat::splat::eval::to_packed;
use omnisplat::splat::train::{TrainParams, Trainer};
use omnisplat::splat::types::{pose_f32, SH_REST};
use omnisplat::splat::{Camera, Dataset, Gaussians, Model, Split};

const W: u32 = 40;
const H: u32 = 32;
const VIEWS: usize = 16;

/// A cluster of 24 coloured, slightly anisotropic Gaussians about the origin.
fn truth() -> Gaussians {
    let n = 24;
    let mut g = Gaussians::default();
    for i in 0..n {
        let a = i as f32 * 2.399_963; // golden angle: spread on a sphere
        let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
        let r = (1.0 - z * z).sqrt();
        g.means
            .push([0.6 * r * a.cos(), 0.6 * r * a.sin(), 0.6 * z]);
        g.log_scales
            .push([(-2.0f32).max(-2.5 + 0.02 * i as f32), -2.2, -2.4]);
        g.quats.push([1.0, 0.1 * (i % 3) as f32, 0.0, 0.05]);
        g.opacity_logits.push(2.0);
        let c = [(i % 3) as f32, ((i + 1) % 3) as f32, ((i + 2) % 3) as f32];
        g.sh_dc.push(c.map(|v| (v * 0.4 + 0.1 - 0.5) / 0.282_094_8));
        g.sh_rest.extend(std::iter::repeat_n(0.0, SH_REST));
    }
    g
}

/// cam_from_world of a camera at `centre` looking at the origin.
fn look_at(centre: DVec3) -> Se3 {
    let forward = (-centre).normalize();
    let right = forward.cross(DVec3::Z).normalize();
    let down = forward.cross(right);
    let r = DMat3::from_cols(right, down, forward).transpose();
    Se3::new(DQuat::from_mat3(&r), -(r * centre))
}

fn camera(pose: &Se3) -> Camera {
    let (rotation, translation) = pose_f32(pose);
    Camera {
        width: W,
        height: H,
        fx: 36.0,
        fy: 36.0,
        cx: W as f32 / 2.0,
        cy: H as f32 / 2.0,
        rotation,
        translation,
        model: omnisplat::splat::types::CameraModel::Pinhole,
    }
}

/// The dataset folder: images rendered from the truth, points3D = the
/// truth's means pushed off by up to 8 cm, grey.
fn write_dataset(dir: &Path) {
    let truth = Model {
        sh_degree: 0,
        gaussians: truth(),
    };
    let mut model = colmap::Model::default();
    model.cameras.insert(
        1,
        colmap::Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: W as u64,
            height: H as u64,
            params: vec![36.0, 36.0, W as f64 / 2.0, H as f64 / 2.0],
        },
    );
    std::fs::create_dir_all(dir.join("images")).unwrap();
    for k in 0..VIEWS {
        let a = k as f64 / VIEWS as f64 * std::f64::consts::TAU;
        let pose = look_at(DVec3::new(
            3.0 * a.cos(),
            3.0 * a.sin(),
            0.8 * (2.0 * a).sin(),
        ));
        let name = format!("view_{k:02}.png");
        let view = omnisplat::splat::View {
            name: name.clone(),
            camera: camera(&pose),
            image: Vec::new(),
            group: k,
            depth: None,
            truth_depth: None,
        };
        let img = omnisplat::splat::eval::render(&Compute::Cpu, &truth, &view, [0.0; 3]).unwrap();
        save_png(&dir.join("images").join(&name), &to_packed(&img, W, H)).unwrap();
        model.images.insert(
            k as u32 + 1,
            colmap::Image {
                id: k as u32 + 1,
                camera_id: 1,
                name,
                cam_from_world: pose,
                points2d: Vec::new(),
            },
        );
    }
    for p in common::jittered_points(&truth.gaussians.means) {
        model.points.insert(p.id, p);
    }
    let sparse = dir.join("sparse").join("0");
    std::fs::create_dir_all(&sparse).unwrap();
    colmap::write_binary(&sparse, &model).unwrap();
}

fn params(iterations: u32) -> TrainParams {
    TrainParams {
        iterations,
        sh_degree: 1,
        sh_every: 100,
        log_every: 10,
        ..Default::default()
    }
}

/// (first logged loss, last logged loss, trained model).
fn train(compute: &Compute, data: &Dataset, iterations: u32) -> (f64, f64, Model) {
    let (train, _) = data.split(Split::Llff8).unwrap();
    let init = Model::from_points(compute, &data.points, &data.colours, 1).unwrap();
    common::train_steps(
        compute,
        &data.views,
        train,
        init,
        params(iterations),
        data.spatial_scale(),
    )
}

fn held_out_psnr(compute: &Compute, data: &Dataset, model: &Model) -> f64 {
    let (_, test) = data.split(Split::Llff8).unwrap();
    let views: Vec<_> = test.iter().map(|&i| &data.views[i]).collect();
    let scores =
        omnisplat::splat::eval::evaluate(compute, model, &views, [0.0; 3], None, None).unwrap();
    omnisplat::splat::eval::means(&scores).0
}

#[test]
fn training_lowers_the_loss_and_raises_held_out_psnr() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let data = Dataset::load(tmp.path(), 1).unwrap();
    assert_eq!(data.views.len(), VIEWS);
    let init = Model::from_points(&Compute::Cpu, &data.points, &data.colours, 1).unwrap();
    let before = held_out_psnr(&Compute::Cpu, &data, &init);
    let (first, last, model) = train(&Compute::Cpu, &data, 300);
    let after = held_out_psnr(&Compute::Cpu, &data, &model);
    eprintln!("loss {first:.4} -> {last:.4}; held-out PSNR {before:.2} -> {after:.2} dB");
    // Measured: loss 0.172 -> 0.061, PSNR 19.2 -> 21.3 dB (no densification:
    // the 24 Gaussians keep their count and only move, reshape and recolour).
    assert!(last < 0.5 * first, "loss {first} -> {last}");
    assert!(after > before + 1.5, "held-out PSNR {before} -> {after}");
}

#[test]
fn same_seed_same_model_and_gpu_agrees_with_cpu() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let data = Dataset::load(tmp.path(), 1).unwrap();
    let (_, _, a) = train(&Compute::Cpu, &data, 20);
    let (_, _, b) = train(&Compute::Cpu, &data, 20);
    assert_eq!(a, b, "two CPU runs with one seed differ");
    if let Some(gpu) = common::gpu_or_skip("trainer GPU vs CPU") {
        let (g0, g1, g) = train(&gpu, &data, 20);
        let (_, _, g2) = train(&gpu, &data, 20);
        assert_eq!(
            g.gaussians, g2.gaussians,
            "two GPU runs with one seed differ"
        );
        assert!(g1 < g0, "GPU loss did not fall: {g0} -> {g1}");
        // f32 kernels against f64 references, 20 Adam steps: the means stay
        // within a small fraction of the scene (Adam moves each parameter by
        // about lr per step, so diverging paths would differ by ~20 lr).
        let worst = a
            .gaussians
            .means
            .iter()
            .zip(&g.gaussians.means)
            .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).abs()).fold(0.0f32, f32::max))
            .fold(0.0f32, f32::max);
        assert!(worst < 2e-3, "GPU and CPU means differ by {worst}");
        let psnr = |m: &Model| held_out_psnr(&Compute::Cpu, &data, m);
        assert!(
            (psnr(&a) - psnr(&g)).abs() < 0.2,
            "{} vs {}",
            psnr(&a),
            psnr(&g)
        );
    }
}

#[test]
fn bad_datasets_are_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    // No sparse/0.
    let e = Dataset::load(tmp.path(), 1).unwrap_err().to_string();
    assert!(e.contains("sparse/0"), "{e}");
    write_dataset(tmp.path());
    // An image of the wrong size.
    let bad = tmp.path().join("images").join("view_03.png");
    save_png(&bad, &to_packed(&vec![0.5; 3 * 8 * 8], 8, 8)).unwrap();
    let e = Dataset::load(tmp.path(), 1).unwrap_err().to_string();
    assert!(e.contains("view_03.png") && e.contains("8×8"), "{e}");
    // A truncated image.
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\n").unwrap();
    let e = Dataset::load(tmp.path(), 1).unwrap_err().to_string();
    assert!(e.contains("view_03.png"), "{e}");
    // Downscaling past the image.
    write_dataset(tmp.path());
    let e = Dataset::load(tmp.path(), 64).unwrap_err().to_string();
    assert!(e.contains("leaves no pixels"), "{e}");
}

#[test]
fn keyframe_split_holds_out_whole_centre_groups() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let mut data = Dataset::load(tmp.path(), 2).unwrap();
    assert_eq!(
        (data.views[0].camera.width, data.views[0].camera.height),
        (W / 2, H / 2)
    );
    assert_eq!(data.views[0].camera.fx, 18.0);
    // Pretend views come in pairs sharing a centre (two faces per keyframe).
    for (i, v) in data.views.iter_mut().enumerate() {
        v.group = i / 2;
    }
    let (train, test) = data.split(Split::Keyframe8).unwrap();
    assert_eq!(test, vec![0, 1]);
    assert_eq!(train.len(), VIEWS - 2);
    let (_, test) = data.split(Split::Llff8).unwrap();
    assert_eq!(test, vec![0, 8]);
}

#[test]
fn cli_train_eval_render() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data);
    let out = tmp.path().join("model");
    let bin = env!("CARGO_BIN_EXE_omnisplat");
    let run = |args: &[&str]| {
        let o = std::process::Command::new(bin)
            .args(["--device", "cpu"])
            .args(args)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let d = data.to_str().unwrap();
    let m = out.to_str().unwrap();
    run(&[
        "train",
        d,
        "--out",
        m,
        "--iterations",
        "60",
        "--checkpoints",
        "30",
        "--split",
        "llff8",
    ]);
    for f in [
        "point_cloud/iteration_30/point_cloud.ply",
        "point_cloud/iteration_60/point_cloud.ply",
        "train_log.csv",
        "eval.csv",
        "test/view_00.png",
        "test/gt/view_00.png",
        "stage.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let model = Model::read(&out.join("point_cloud/iteration_60/point_cloud.ply")).unwrap();
    assert_eq!(model.sh_degree, 3);
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stage.json")).unwrap()).unwrap();
    let train_psnr = record["counts"]["test_psnr"].as_f64().unwrap();
    let ev = tmp.path().join("eval");
    run(&[
        "eval",
        m,
        d,
        "--out",
        ev.to_str().unwrap(),
        "--split",
        "llff8",
    ]);
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ev.join("stage.json")).unwrap()).unwrap();
    assert_eq!(record["counts"]["views"], 2);
    assert!((record["counts"]["psnr"].as_f64().unwrap() - train_psnr).abs() < 1e-3);
    let rd = tmp.path().join("render");
    run(&["render", m, d, "--out", rd.to_str().unwrap()]);
    assert!(rd.join("renders/view_15.png").is_file());
    // Missing dataset: an error naming it, non-zero exit, no output folder.
    let o = std::process::Command::new(bin)
        .args(["--device", "cpu", "train", "/nonexistent/ds", "--out"])
        .arg(tmp.path().join("never"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/ds"));
    assert!(!tmp.path().join("never").exists());
    // A budget below the init: refused before training with both numbers.
    let o = std::process::Command::new(bin)
        .args([
            "--device",
            "cpu",
            "train",
            d,
            "--vram-budget",
            "100KiB",
            "--out",
        ])
        .arg(tmp.path().join("over"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("budget 100.00 KiB is too small") && err.contains("needs a predicted"),
        "{err}"
    );
    assert!(!tmp.path().join("over").join("stage.json").exists());
    // Not a size: clap names the flag.
    let o = std::process::Command::new(bin)
        .args(["train", d, "--vram-budget", "lots", "--out"])
        .arg(tmp.path().join("over"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a size"));
}

/// The whole chain the trainer differentiates, projection → binning →
/// rasterization, against central differences of the forward chain: this
/// is where the two slices' conventions meet (the conic's off-diagonal `b`
/// appears twice in the quadratic form; the rasterizer's gradient is with
/// respect to that one stored value, so the projection must halve it into
/// the symmetric matrix's two entries). A factor-2 or sign slip in any
/// shared term shows up here, though each slice passes its own test.
#[test]
fn chain_gradient_matches_finite_differences() {
    use omnisplat::kernels::{splat_intersect, splat_project_bwd, splat_project_fwd};
    use omnisplat::kernels::{splat_raster_bwd, splat_raster_fwd};
    let mut g = truth();
    g.means.truncate(6);
    g.log_scales.truncate(6);
    g.quats.truncate(6);
    g.opacity_logits.truncate(6);
    g.sh_dc.truncate(6);
    g.sh_rest.truncate(6 * SH_REST);
    for (i, o) in g.opacity_logits.iter_mut().enumerate() {
        *o = -0.5 + 0.2 * i as f32; // alphas well inside (MIN_ALPHA, MAX_ALPHA)
    }
    // Big enough that every splat reaches every pixel well above
    // MIN_ALPHA: the cutoff is a step in the forward model (a pixel leaves
    // a splat's support with a jump of MIN_ALPHA·colour) that no analytic
    // gradient sees, and finite differences across it would measure it.
    for (i, s) in g.log_scales.iter_mut().enumerate() {
        *s = [0.4 - 0.05 * i as f32, 0.3, 0.35];
    }
    for (i, v) in g.sh_rest.iter_mut().enumerate() {
        *v = 0.05 * (((i * 37) % 11) as f32 / 10.0 - 0.5);
    }
    let cam = camera(&look_at(DVec3::new(2.6, 0.9, 0.5)));
    let degree = 2;
    let bg = [0.2, 0.1, 0.3];
    let weights: Vec<f64> = (0..3 * cam.pixels())
        .map(|i| (((i * 7919) % 101) as f64 / 100.0) - 0.5)
        .collect();
    let loss = |g: &Gaussians| -> f64 {
        let splats = splat_project_fwd::project_reference(g, &cam, degree);
        let bins = splat_intersect::bin_reference(&splats, &cam);
        let out = splat_raster_fwd::rasterize_reference_f64(&splats, &bins, &cam, bg);
        out.image.iter().zip(&weights).map(|(a, b)| a * b).sum()
    };
    let splats = splat_project_fwd::project_reference(&g, &cam, degree);
    assert!(splats.iter().all(|s| s.extent != [0.0, 0.0]), "all in view");
    for s in &splats {
        for (x, y) in [
            (0.5, 0.5),
            (W as f64 - 0.5, 0.5),
            (0.5, H as f64 - 0.5),
            (W as f64 - 0.5, H as f64 - 0.5),
        ] {
            let a = splat_raster_fwd::alpha_at(s, x, y);
            assert!(a > 3.0 / 255.0 && a < 0.9, "alpha {a} at a corner");
        }
    }
    let bins = splat_intersect::bin_reference(&splats, &cam);
    let out = splat_raster_fwd::rasterize_reference(&splats, &bins, &cam, bg);
    let v_image: Vec<f32> = weights.iter().map(|&w| w as f32).collect();
    let v_splats = splat_raster_bwd::rasterize_backward_reference(
        &splats, &bins, &cam, bg, &out, &v_image, None,
    );
    let grad = splat_project_bwd::project_backward_reference(&g, &cam, degree, &v_splats);

    // Every parameter of every group, by a flat view of both.
    fn slots(g: &mut Gaussians) -> Vec<(&'static str, &mut f32)> {
        let mut v: Vec<(&'static str, &mut f32)> = Vec::new();
        v.extend(g.means.iter_mut().flatten().map(|x| ("means", x)));
        v.extend(g.log_scales.iter_mut().flatten().map(|x| ("log_scales", x)));
        v.extend(g.quats.iter_mut().flatten().map(|x| ("quats", x)));
        v.extend(g.opacity_logits.iter_mut().map(|x| ("opacity", x)));
        v.extend(g.sh_dc.iter_mut().flatten().map(|x| ("sh_dc", x)));
        v.extend(g.sh_rest.iter_mut().map(|x| ("sh_rest", x)));
        v
    }
    let mut grad = grad;
    let analytic: Vec<(&str, f64)> = slots(&mut grad)
        .into_iter()
        .map(|(n, x)| (n, *x as f64))
        .collect();
    let n_params = analytic.len();
    let scale = analytic.iter().map(|a| a.1.abs()).fold(0.0, f64::max);
    let (mut checked, mut worst) = (0, 0.0f64);
    for (k, &(name, a)) in analytic.iter().enumerate() {
        let h = 1e-3f32;
        let mut plus = g.clone();
        *slots(&mut plus)[k].1 += h;
        let mut minus = g.clone();
        *slots(&mut minus)[k].1 -= h;
        let fd = (loss(&plus) - loss(&minus)) / (2.0 * h as f64);
        // sh_rest above the active degree must be exactly zero both ways.
        let err = (fd - a).abs() / (a.abs().max(fd.abs()) + 1e-3 * scale);
        if a.abs() > 1e-2 * scale {
            checked += 1;
        }
        worst = worst.max(err);
        assert!(
            err < 2e-2,
            "{name} #{k}: analytic {a}, finite difference {fd}"
        );
    }
    eprintln!("{checked} non-trivial of {n_params} parameters, worst relative error {worst:.2e}");
    assert!(checked >= 40, "only {checked} parameters carry a gradient");
}

/// Density control inside the loop: with an early, frequent schedule the
/// Gaussian count changes, the parameters stay finite, the loss keeps
/// falling, and a second run with the same seed gives the same model (on
/// each device).
#[test]
fn densification_runs_inside_the_loop() {
    use omnisplat::splat::densify::DensifyParams;
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let data = Dataset::load(tmp.path(), 1).unwrap();
    let (train_views, _) = data.split(Split::Llff8).unwrap();
    let run = |compute: &Compute| {
        let init = Model::from_points(compute, &data.points, &data.colours, 1).unwrap();
        let mut p = params(80);
        p.densify = Some(DensifyParams {
            densify_from: 10,
            densify_every: 20,
            // Up to the last iteration, which must not densify.
            densify_until: 90,
            opacity_reset_every: 50,
            grad_threshold: 2e-5,
            ..Default::default()
        });
        let mut t = Trainer::new(
            compute,
            &data.views,
            train_views.clone(),
            init,
            p,
            data.spatial_scale(),
        )
        .unwrap();
        let mut losses = Vec::new();
        for _ in 0..80 {
            if let Some(r) = t.step().unwrap() {
                losses.push(r.loss);
            }
        }
        let reports: Vec<_> = t.densifications().to_vec();
        (t.model().unwrap(), reports, losses)
    };
    let mut devices = vec![Compute::Cpu];
    devices.extend(common::gpu_or_skip("densification in the trainer"));
    for compute in &devices {
        let (model, reports, losses) = run(compute);
        let (again, _, _) = run(compute);
        assert_eq!(
            model,
            again,
            "{}: same seed, different model",
            compute.device_name()
        );
        // Densifications at 20, 40, 60 (after 10; not at 80, the last).
        assert_eq!(
            reports.iter().map(|r| r.0).collect::<Vec<_>>(),
            vec![20, 40, 60]
        );
        let grown: usize = reports.iter().map(|r| r.1.cloned + r.1.split).sum();
        assert!(
            grown > 0,
            "{}: nothing cloned or split: {reports:?}",
            compute.device_name()
        );
        assert_eq!(model.gaussians.len(), reports.last().unwrap().1.after);
        let g = &model.gaussians;
        assert!(g
            .means
            .iter()
            .flatten()
            .chain(g.log_scales.iter().flatten())
            .all(|x| x.is_finite()));
        assert!(
            losses.last().unwrap() < &losses[0],
            "{}: {losses:?}",
            compute.device_name()
        );
        eprintln!("{}: {reports:?}", compute.device_name());
    }
}

/// `n` small Gaussians spread through a 0.7 m ball at the origin (where
/// every camera looks), deterministic.
fn dense_init(n: usize) -> Model {
    let mut g = Gaussians::default();
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut unit = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    while g.len() < n {
        let p = [2.0 * unit() - 1.0, 2.0 * unit() - 1.0, 2.0 * unit() - 1.0];
        if p.iter().map(|x| x * x).sum::<f32>() > 1.0 {
            continue;
        }
        g.means.push(p.map(|x| 0.7 * x));
        g.log_scales.push([(0.004 + 0.01 * unit()).ln(); 3]);
        g.quats.push([1.0, 0.0, 0.0, 0.0]);
        g.opacity_logits.push(-1.0);
        g.sh_dc.push([unit() - 0.5, unit() - 0.5, unit() - 0.5]);
        g.sh_rest.extend(std::iter::repeat_n(0.0, SH_REST));
    }
    Model {
        sh_degree: 1,
        gaussians: g,
    }
}

/// The device-memory planner: a budget sets a densification cap that the
/// run holds on both devices (a low gradient threshold wants more), and on
/// a GPU the measured peak is within 5 % of the prediction at the largest
/// size the run reached. A budget below the init is refused.
#[test]
fn memory_plan_predicts_the_measured_peak_and_its_cap_holds() {
    use omnisplat::gpu::GpuOptions;
    use omnisplat::splat::densify::DensifyParams;
    use omnisplat::splat::memory_plan::{self, Footprint};
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let data = Dataset::load(tmp.path(), 1).unwrap();
    let (train_views, _) = data.split(Split::Llff8).unwrap();
    let init = dense_init(12_000);
    let views: Vec<_> = train_views.iter().map(|&i| &data.views[i]).collect();
    let fp = Footprint::measure(&views, &init.gaussians, 16).unwrap();
    let budget = fp.estimate(15_000).total_bytes;
    let plan = memory_plan::plan(fp, budget, 12_000, None).unwrap();
    assert_eq!(plan.max_gaussians, 15_000);
    let e = memory_plan::plan(fp, fp.estimate(12_000).total_bytes - 1, 12_000, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("too small") && e.contains("12000 Gaussians"),
        "{e}"
    );
    let mut devices = vec![Compute::Cpu];
    devices.extend(common::gpu_with_or_skip(
        "memory plan against the measured peak",
        GpuOptions::default(),
    ));
    for compute in &devices {
        let mut p = params(40);
        p.densify = Some(DensifyParams {
            densify_from: 5,
            densify_every: 10,
            densify_until: 36,
            opacity_reset_every: 0,
            grad_threshold: 1e-7,
            max_gaussians: Some(plan.max_gaussians as u32),
            ..Default::default()
        });
        if let Some(ctx) = compute.gpu() {
            ctx.trim_pool();
            ctx.reset_peak_memory();
        }
        let mut t = Trainer::new(
            compute,
            &data.views,
            train_views.clone(),
            init.clone(),
            p,
            data.spatial_scale(),
        )
        .unwrap();
        for _ in 0..40 {
            t.step().unwrap();
        }
        // As the train stage does: the model comes back before the peak is read.
        let trained = t.model().unwrap();
        assert_eq!(trained.gaussians.len(), t.len());
        let name = compute.device_name();
        let reached = t.max_len();
        let capped = t
            .densifications()
            .iter()
            .filter(|(_, r)| r.grad_threshold > 1e-7)
            .count();
        eprintln!("{name}: {reached} Gaussians at most, {capped} capped densifications");
        assert!(reached <= 15_000, "{name}: {reached} over the cap");
        assert!(
            reached >= 14_000,
            "{name}: the cap did not bind ({reached})"
        );
        assert!(capped > 0, "{name}: no densification was capped");
        if compute.gpu().is_some() {
            let measured = compute.peak_device_bytes();
            let predicted = fp.estimate(reached as u64);
            let err = measured as f64 / predicted.total_bytes as f64 - 1.0;
            eprintln!(
                "{name}: measured peak {measured} B, predicted {} B ({:+.2} %): {predicted:?}",
                predicted.total_bytes,
                100.0 * err
            );
            assert!(
                err.abs() <= 0.05,
                "{name}: measured {measured}, predicted {predicted:?}"
            );
            assert!(
                measured as f64 <= budget as f64 * 1.05,
                "{name}: {measured} over the budget {budget}"
            );
        }
    }
}

#[test]
fn sweep_trains_each_variant_and_seed_and_tabulates_their_records() {
    // A run folder with two fused variants of the tiny scene: vanilla, and
    // an "ours_n1" whose points3D are the same (the sweep does not care
    // what a variant holds, only that it trains them alike).
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path();
    write_dataset(&run.join("fuse/vanilla"));
    write_dataset(&run.join("fuse/ours_n1"));
    let params = omnisplat::stages::sweep::SweepParams {
        ns: vec![1],
        no_prism: false,
        seeds: vec![0, 3],
        cameras: vec![omnisplat::splat::dataset::ViewCamera::Pinhole],
        depth: false,
        train: omnisplat::stages::train::TrainStageParams {
            train: TrainParams {
                densify: None,
                ..params(30)
            },
            downscale: 1,
            split: Split::Llff8,
            checkpoints: Vec::new(),
            vram_budget: None,
            ..Default::default()
        },
    };
    let t = omnisplat::stages::sweep::run(&Compute::Cpu, run, &params).unwrap();
    assert_eq!(t.runs.len(), 4);
    for r in &t.runs {
        let dir = run.join(format!("sweep/{}/seed_{}", r.variant, r.seed));
        let rec: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("stage.json")).unwrap()).unwrap();
        assert_eq!(rec["parameters"]["params"]["train"]["seed"], r.seed);
        assert_eq!(rec["counts"]["test_psnr"].as_f64().unwrap(), r.psnr);
        assert_eq!(rec["counts"]["iterations"], 30);
        assert!(dir
            .join("point_cloud/iteration_30/point_cloud.ply")
            .is_file());
        assert!(r.model_mb > 0.0);
    }
    // Same dataset, same seed: same result; another seed: another order.
    let psnr = |v: &str, s: u64| {
        t.runs
            .iter()
            .find(|r| r.variant == v && r.seed == s)
            .unwrap()
            .psnr
    };
    assert_eq!(psnr("vanilla", 0), psnr("ours_n1", 0));
    assert_ne!(psnr("vanilla", 0), psnr("vanilla", 3));
    let ours = &t.variants[1];
    assert_eq!(ours.delta_psnr, Some(0.0));
    assert_eq!(ours.delta_exceeds_spread, Some(false));
    let csv = std::fs::read_to_string(run.join("sweep/sweep.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3);
    // A second sweep reuses every training (their records are untouched).
    let stamp = |v: &str| {
        std::fs::metadata(run.join(format!("sweep/{v}/seed_0/stage.json")))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = stamp("ours_n1");
    let again = omnisplat::stages::sweep::run(&Compute::Cpu, run, &params).unwrap();
    assert_eq!(again, t);
    assert_eq!(stamp("ours_n1"), before);
}

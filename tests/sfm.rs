//! The SfM stage end to end on a synthetic drive: every keyframe registered,
//! poses close to the truth after a similarity alignment, a COLMAP dataset
//! that our reader and pycolmap load, a rig that stays rigid in the export,
//! the same artifacts on a rerun; and the bad inputs (black and overexposed
//! keyframes, no motion, a non-pinhole model to import).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;

use omnisplat::artifacts::{StageRecord, StageWriter};
use omnisplat::geometry::cubemap::Face;
use omnisplat::gpu::Compute;
use omnisplat::io::colmap;
use omnisplat::kernels::erp_cubemap::Filter;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::stages::sfm::{self, SfmParams};
use omnisplat::synth::{self, SynthParams};

/// A 36-frame drive (moving, a stop, the turn) at 1024x512: 256 px faces.
fn drive(dir: &Path) -> (PathBuf, PathBuf) {
    let log = dir.join("log");
    let mut p = SynthParams {
        frames: 36,
        erp_width: 1024,
        seed: 3,
        gt_samples_per_m2: 0.1,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 600;
    synth::run(&p, &log).unwrap();
    let out = dir.join("run");
    let options = RunOptions {
        log: log.clone(),
        out: out.clone(),
        ingest: Default::default(),
        face_size: None,
        filter: Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: None,
        colorize: Default::default(),
        gt_colours: None,
        prism: Default::default(),
        keyframes: Default::default(),
        sfm: Some(SfmParams::default()),
        align: Default::default(),
        ground_truth_frames: Some(log.join("gt/rig_frames.tum")),
        train: None,
    };
    pipeline::run(&Compute::Cpu, &options).unwrap();
    (log, out)
}

fn record(stage_dir: &Path) -> StageRecord {
    serde_json::from_slice(&std::fs::read(stage_dir.join("stage.json")).unwrap()).unwrap()
}

fn count(r: &StageRecord, key: &str) -> f64 {
    r.counts
        .get(key)
        .and_then(|v| v.as_f64())
        .unwrap_or_else(|| panic!("stage.json has no numeric {key}: {:?}", r.counts))
}

#[test]
fn synthetic_drive_reconstructs_and_exports_a_colmap_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, run) = drive(tmp.path());
    let sfm_dir = run.join("sfm");
    let r = record(&sfm_dir);
    eprintln!("sfm counts: {:?}", r.counts);
    let keyframes = count(&r, "keyframes");
    assert!(keyframes >= 8.0, "{:?}", r.counts);
    assert_eq!(count(&r, "registered_keyframes"), keyframes);
    assert!(
        count(&r, "textured_registered_ratio") >= 0.95,
        "{:?}",
        r.counts
    );
    // 256 px faces here (the default log's 512 px faces do better; see
    // README). Measured: median rotation error 0.0225 deg, centre error
    // 0.082 % of the trajectory, median reprojection 0.233 px, 1,710 points;
    // each bound is about twice that.
    assert!(
        count(&r, "median_rotation_error_deg") < 0.05,
        "{:?}",
        r.counts
    );
    assert!(count(&r, "centre_error_percent") < 0.17, "{:?}", r.counts);
    assert!(
        count(&r, "reprojection_error_median_px") < 0.5,
        "{:?}",
        r.counts
    );
    assert!(count(&r, "points") > 900.0, "{:?}", r.counts);

    // The dataset: binary and text agree, every image file is there.
    let sparse = sfm_dir.join("sparse/0");
    let bin = colmap::read_binary(&sparse).unwrap();
    let txt = colmap::read_text(&sparse).unwrap();
    assert_eq!(bin.images.len(), txt.images.len());
    assert_eq!(bin.points.len(), txt.points.len());
    for (id, a) in &bin.images {
        let b = &txt.images[id];
        assert_eq!(a.name, b.name);
        assert!(
            a.cam_from_world
                .rotation
                .angle_between(b.cam_from_world.rotation)
                < 1e-6
        );
        assert!((a.cam_from_world.translation - b.cam_from_world.translation).length() < 1e-9);
        assert!(sfm_dir.join("images").join(&a.name).is_file(), "{}", a.name);
    }
    assert_eq!(bin.images.len() as f64, 6.0 * keyframes);
    let cam = &bin.cameras[&1];
    assert_eq!(cam.model.name(), "PINHOLE");
    assert_eq!((cam.width, cam.height), (256, 256));

    // The rig is rigid in the export: six faces, one centre, face rotations exact.
    let mut by_frame: HashMap<String, Vec<&colmap::Image>> = HashMap::new();
    for im in bin.images.values() {
        let frame = im.name.rsplit_once('_').unwrap().0.to_string();
        by_frame.entry(frame).or_default().push(im);
    }
    for (frame, faces) in &by_frame {
        assert_eq!(faces.len(), 6, "{frame}");
        let f = faces.iter().find(|i| i.name.ends_with("_F.png")).unwrap();
        let centre = f.cam_from_world.inverse().translation;
        for im in faces {
            assert!((im.cam_from_world.inverse().translation - centre).length() < 1e-9);
            let letter = &im.name[im.name.len() - 5..im.name.len() - 4];
            let face = Face::ALL.iter().find(|x| x.letter() == letter).unwrap();
            // R_face_F = R_face_pano R_pano_F.
            let rel = im.cam_from_world.rotation * f.cam_from_world.rotation.inverse();
            let want = glam::DQuat::from_mat3(
                &(face.rotation_pano_face().transpose() * Face::F.rotation_pano_face()),
            );
            assert!(rel.angle_between(want) < 1e-6, "{}", im.name);
        }
    }

    // COLMAP's own reader.
    let script = r#"
import sys, pycolmap
r = pycolmap.Reconstruction(sys.argv[1])
obs = sum(len(p.track.elements) for p in r.points3D.values())
print(len(r.cameras), len(r.images), len(r.points3D), obs)
for i in sorted(r.images):
    p = r.images[i].cam_from_world()
    print(i, *p.rotation.quat, *p.translation)  # x y z w, then t
"#;
    if let Some(text) = common::pycolmap("sfm export", script, &sparse) {
        let mut lines = text.lines();
        let f: Vec<usize> = lines
            .next()
            .unwrap()
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        let obs: usize = bin.points.values().map(|p| p.track.len()).sum();
        assert_eq!(
            f,
            vec![1, bin.images.len(), bin.points.len(), obs],
            "{text}"
        );
        let mut poses = 0;
        for line in lines {
            let v: Vec<f64> = line
                .split_whitespace()
                .map(|x| x.parse().unwrap())
                .collect();
            let ours = bin.images[&(v[0] as u32)].cam_from_world;
            let q = glam::DQuat::from_xyzw(v[1], v[2], v[3], v[4]);
            assert!(
                q.dot(ours.rotation).abs() > 1.0 - 1e-12,
                "image {}: {line}",
                v[0]
            );
            assert!((glam::DVec3::new(v[5], v[6], v[7]) - ours.translation).length() < 1e-9);
            poses += 1;
        }
        assert_eq!(poses, bin.images.len());
    }

    // Same input, same seed: the same artifacts.
    let again = tmp.path().join("again");
    let writer = StageWriter::begin(&again, "sfm", serde_json::json!({}), vec![], vec![]).unwrap();
    let ingested = omnisplat::stages::ingest::load(&run.join("ingest")).unwrap();
    sfm::run(
        &Compute::Cpu,
        &run.join("cubemap"),
        &sfm::frame_times(&ingested),
        None,
        &SfmParams::default(),
        writer,
    )
    .unwrap();
    for name in ["sparse/0/images.bin", "sparse/0/points3D.bin", "poses.json"] {
        assert_eq!(
            std::fs::read(sfm_dir.join(name)).unwrap(),
            std::fs::read(again.join(name)).unwrap(),
            "{name} differs between two runs"
        );
    }

    // Importing the exported model brings it back unchanged.
    let imported = tmp.path().join("imported");
    let writer =
        StageWriter::begin(&imported, "sfm", serde_json::json!({}), vec![], vec![]).unwrap();
    sfm::import(
        &Compute::Cpu,
        &sparse,
        Some(&sfm_dir.join("images")),
        writer,
    )
    .unwrap();
    let back = colmap::read_binary(&imported.join("sparse/0")).unwrap();
    assert_eq!(back.images.len(), bin.images.len());
    assert_eq!(back.points.len(), bin.points.len());
    assert!(imported.join("images").join(&bin.images[&1].name).is_file());

    // The run went on to align and fuse. This drive is straight (36 frames
    // down one street), so the rotation about it is not in the trajectories:
    // the similarity is refused with that reason, the gate turns the LiDAR
    // off, and fuse writes the vanilla dataset only.
    let a = record(&run.join("align"));
    eprintln!("align counts: {:?}", a.counts);
    let refused = a.counts["similarity_refused"].as_str().unwrap_or_default();
    assert!(refused.contains("line"), "{:?}", a.counts);
    assert_eq!(
        a.counts["decision"],
        serde_json::json!("vanilla"),
        "{:?}",
        a.counts
    );
    let alignment = omnisplat::align::read_alignment(&run.join("align")).unwrap();
    assert!(!alignment.lidar_reinforcement);
    let fuse = run.join("fuse");
    assert!(fuse.join("vanilla/init.ply").is_file());
    assert!(fuse.join("vanilla/sparse/0/points3D.bin").is_file());
    assert!(!fuse.join("no-prism").exists() && !fuse.join("ours_n10").exists());

    // Bad keyframes: black, overexposed and all-sky (a smooth gradient)
    // faces are counted failures, not a crash.
    let cube = tmp.path().join("cube-bad");
    copy_dir(&run.join("cubemap"), &cube);
    let names: Vec<String> = serde_json::from_slice::<serde_json::Value>(
        &std::fs::read(cube.join("cameras.json")).unwrap(),
    )
    .unwrap()["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame"].as_str().unwrap().to_string())
        .collect();
    let n = names.len();
    let black = |_: u32, _: u32| image::Rgba([0, 0, 0, 255]);
    let white = |_: u32, _: u32| image::Rgba([255, 255, 255, 255]);
    let sky = |_: u32, y: u32| image::Rgba([90 + (y / 8) as u8, 150 + (y / 8) as u8, 235, 255]);
    let bad_frames = [&names[n - 1], &names[n - 2], &names[n - 3]];
    for (frame, paint) in
        bad_frames
            .iter()
            .zip([&black as &dyn Fn(u32, u32) -> image::Rgba<u8>, &white, &sky])
    {
        for face in Face::ALL {
            let path = cube.join(format!("{frame}_{}.png", face.letter()));
            image::RgbaImage::from_fn(256, 256, paint)
                .save(&path)
                .unwrap();
        }
    }
    let bad_out = tmp.path().join("sfm-bad");
    sfm_on(&cube, &bad_out).unwrap();
    let bad = record(&bad_out);
    assert_eq!(count(&bad, "failed_keyframes"), 3.0, "{:?}", bad.counts);
    assert_eq!(count(&bad, "registered_keyframes"), keyframes - 3.0);
    for frame in bad_frames {
        assert!(
            bad.warnings.iter().any(|w| w.contains(frame.as_str())),
            "{:?}",
            bad.warnings
        );
    }

    // Too few matches: only black frames. A clear error naming the cause.
    let dark = tmp.path().join("cube-dark");
    fake_cubemap(&dark, "dark", 3, |_, path| {
        image::RgbaImage::from_fn(256, 256, black)
            .save(path)
            .unwrap();
    });
    let dark_out = tmp.path().join("sfm-dark");
    let err = sfm_on(&dark, &dark_out).unwrap_err().to_string();
    assert!(err.contains("enough verified matches"), "{err}");
    assert_eq!(count(&record(&dark_out), "initialisation_failed"), 1.0);

    // No motion: the first keyframe three times. A clear error, and the
    // failure counted in stage.json.
    let still = tmp.path().join("cube-still");
    fake_cubemap(&still, "still", 3, |face, path| {
        std::fs::copy(
            cube.join(format!("{}_{}.png", names[0], face.letter())),
            path,
        )
        .unwrap();
    });
    let still_out = tmp.path().join("sfm-still");
    let err = sfm_on(&still, &still_out).unwrap_err().to_string();
    assert!(err.contains("initialise"), "{err}");
    let failed = record(&still_out);
    assert_eq!(count(&failed, "initialisation_failed"), 1.0);
    assert!(!still_out.join("sparse").exists());
}

/// The sfm stage with default parameters from a cubemap folder into `out`.
fn sfm_on(cube: &Path, out: &Path) -> omnisplat::Result<StageRecord> {
    let writer = StageWriter::begin(out, "sfm", serde_json::json!({}), vec![], vec![])?;
    let (_, record) = sfm::run(
        &Compute::Cpu,
        cube,
        &HashMap::new(),
        None,
        &SfmParams::default(),
        writer,
    )?;
    Ok(record)
}

/// A cubemap stage folder of `frames` keyframes named `<prefix><i>` with
/// 256 px faces that `paint(face, path)` writes.
fn fake_cubemap(dir: &Path, prefix: &str, frames: usize, paint: impl Fn(Face, &Path)) {
    std::fs::create_dir_all(dir).unwrap();
    let mut listed = Vec::new();
    for i in 0..frames {
        let mut faces = Vec::new();
        for face in Face::ALL {
            let file = format!("{prefix}{i}_{}.png", face.letter());
            paint(face, &dir.join(&file));
            faces.push(serde_json::json!({"face": face.letter(), "file": file, "width": 256, "height": 256}));
        }
        listed.push(serde_json::json!({"frame": format!("{prefix}{i}"), "faces": faces}));
    }
    std::fs::write(
        dir.join("cameras.json"),
        serde_json::to_vec(&serde_json::json!({ "frames": listed })).unwrap(),
    )
    .unwrap();
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
}

#[test]
fn importing_a_non_pinhole_model_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("model");
    std::fs::create_dir_all(&model).unwrap();
    std::fs::write(
        model.join("cameras.txt"),
        "# Camera list\n1 OPENCV 640 480 500 500 320 240 0.1 0.01 0 0\n",
    )
    .unwrap();
    std::fs::write(model.join("images.txt"), "").unwrap();
    std::fs::write(model.join("points3D.txt"), "").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_omnisplat"))
        .args(["--device", "cpu", "sfm", "--import"])
        .arg(&model)
        .arg("--out")
        .arg(tmp.path().join("sfm"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("OPENCV") && err.contains("cameras.txt"),
        "{err}"
    );
    assert!(!tmp.path().join("sfm").exists() && !tmp.path().join("sfm.partial").exists());
}

/// The four real 360° photos in ../shared (a few metres apart around one
/// building), when that folder is there: every keyframe registers.
#[test]
fn real_panoramas_register() {
    let Some(photos) = common::shared_data_or_skip("real_panoramas_register", "real-erp") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let cube = tmp.path().join("cube");
    omnisplat::stages::cubemap::run(
        &Compute::Cpu,
        &omnisplat::stages::cubemap::CubemapParams {
            input: photos,
            face_size: Some(768),
            filter: Filter::Bilinear,
        },
        &cube,
    )
    .unwrap();
    let out = tmp.path().join("sfm");
    sfm_on(&cube, &out).unwrap();
    let r = record(&out);
    eprintln!("real sfm counts: {:?}", r.counts);
    assert_eq!(count(&r, "registered_keyframes"), 4.0, "{:?}", r.counts);
    // Measured: median reprojection 0.27 px, 996 points.
    assert!(
        count(&r, "reprojection_error_median_px") < 0.6,
        "{:?}",
        r.counts
    );
    assert!(count(&r, "points") > 500.0, "{:?}", r.counts);
}

/// Cubemap folders SfM cannot use fail before any work, naming the problem.
#[test]
fn bad_cubemap_folders_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let grey = |_: Face, path: &Path| {
        image::RgbaImage::from_pixel(256, 256, image::Rgba([128, 128, 128, 255]))
            .save(path)
            .unwrap();
    };
    let edit = |name: &str, change: &dyn Fn(&mut serde_json::Value)| -> String {
        let dir = tmp.path().join(name);
        fake_cubemap(&dir, "k", 2, grey);
        let path = dir.join("cameras.json");
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        change(&mut v);
        std::fs::write(&path, serde_json::to_vec(&v).unwrap()).unwrap();
        let out = tmp.path().join(format!("{name}-out"));
        let err = sfm_on(&dir, &out).unwrap_err().to_string();
        assert!(!out.exists(), "{name}: a stage folder was written");
        err
    };
    let e = edit("escape", &|v| v["frames"][0]["frame"] = "../../x".into());
    assert!(e.contains("../../x") && e.contains("cameras.json"), "{e}");
    let e = edit("twice", &|v| v["frames"][1]["frame"] = "k0".into());
    assert!(e.contains("listed twice"), "{e}");
    let e = edit("order", &|v| {
        v["frames"][0]["faces"][0]["face"] = "U".into()
    });
    assert!(e.contains("expected"), "{e}");
    let e = edit("size", &|v| {
        v["frames"][1]["faces"][2]["width"] = 128.into()
    });
    assert!(e.contains("square"), "{e}");
    let e = edit("missing", &|v| {
        v["frames"][1]["faces"][3]["file"] = "nope.png".into()
    });
    assert!(e.contains("nope.png") && e.contains("missing"), "{e}");
    let e = edit("garbage", &|v| *v = serde_json::json!({"frames": 3}));
    assert!(e.contains("not a cubemap cameras.json"), "{e}");
}

//! The fuse stage on a small synthetic run folder whose upstream stages
//! (sfm, colorize, prism, align) are written here directly: the datasets
//! per variant, the LiDAR in the SfM frame, init.ply read back byte by byte
//! against the original 3DGS layout, pycolmap loading each dataset, the
//! gate switching the LiDAR off, and bad input.

mod common;

use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};
use omnisplat::align::gate::{Alignment, Decision, ALIGNMENT_FILE};
use omnisplat::artifacts::{StageRecord, StageWriter};
use omnisplat::geometry::pose::Se3;
use omnisplat::geometry::similarity::Sim3;
use omnisplat::gpu::Compute;
use omnisplat::io::colmap::{self, Camera, CameraModel, Image, Model, Point3D};
use omnisplat::io::image::save_png;
use omnisplat::io::pointcloud::{write_scan, PointCloud, ScanFormat};
use omnisplat::kernels::conformance::case_image;
use omnisplat::stages::fuse::{self, FuseParams, FuseStage};
use omnisplat::stages::{run_stage, Context, Reuse, Status};

/// `S_world_sfm` of the synthetic run: scale, rotation and translation all
/// non-trivial, so a wrong direction or order shows.
fn world_from_sfm() -> Sim3 {
    Sim3 {
        scale: 2.5,
        rotation: DQuat::from_euler(glam::EulerRot::ZYX, 0.7, -0.3, 0.2),
        translation: DVec3::new(4.0, -2.0, 1.5),
    }
}

fn sfm_model() -> Model {
    let mut m = Model::default();
    m.cameras.insert(
        1,
        Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 16,
            height: 16,
            params: vec![8.0, 8.0, 8.0, 8.0],
        },
    );
    for id in 1..=3u32 {
        m.images.insert(
            id,
            Image {
                id,
                camera_id: 1,
                name: format!("frame_{id:03}_F.png"),
                cam_from_world: Se3::new(
                    DQuat::from_rotation_y(0.2 * id as f64),
                    DVec3::new(0.3 * id as f64, 0.0, 1.0),
                ),
                points2d: vec![(4.5, 5.5, Some(10)), (9.0, 9.0, Some(12)), (2.0, 3.0, None)],
            },
        );
    }
    for (id, xyz, rgb) in [
        (10u64, DVec3::new(0.5, 0.2, 3.0), [200u8, 40, 10]),
        (12, DVec3::new(-0.4, 0.1, 2.5), [0, 128, 255]),
    ] {
        let track = (1..=3).map(|i| (i, if id == 10 { 0 } else { 1 })).collect();
        m.points.insert(
            id,
            Point3D {
                id,
                xyz,
                rgb,
                error: 0.4,
                track,
            },
        );
    }
    m
}

/// The LiDAR map's points in the SfM frame (a small grid on two planes),
/// with colours.
fn lidar_in_sfm() -> (Vec<DVec3>, Vec<[u8; 3]>) {
    let mut p = Vec::new();
    let mut c = Vec::new();
    for i in 0..6 {
        for j in 0..5 {
            p.push(DVec3::new(i as f64 * 0.1, j as f64 * 0.15, 3.0));
            c.push([(i * 40) as u8, (j * 50) as u8, 90]);
            p.push(DVec3::new(-1.0, i as f64 * 0.12, 2.0 + j as f64 * 0.1));
            c.push([10, (i * 30) as u8, (j * 60) as u8]);
        }
    }
    (p, c)
}

fn cloud(points: &[DVec3], rgb: &[[u8; 3]]) -> PointCloud {
    PointCloud {
        points: points.iter().map(|p| p.as_vec3().to_array()).collect(),
        rgb: Some(rgb.to_vec()),
        ..Default::default()
    }
}

/// A stage folder of `run` written with `fill`, committed as a real stage.
fn stage(
    run: &Path,
    name: &str,
    parameters: serde_json::Value,
    fill: impl FnOnce(&Path) -> Vec<String>,
) {
    let mut w = StageWriter::begin(&run.join(name), name, parameters, vec![], vec![]).unwrap();
    for out in fill(w.dir()) {
        w.record_output(&out);
    }
    w.commit(&Compute::Cpu).unwrap();
}

fn write_alignment(dir: &Path, a: &Alignment) {
    std::fs::write(dir.join(ALIGNMENT_FILE), serde_json::to_vec(a).unwrap()).unwrap();
}

/// The log's panoramas (32 x 16) of the three keyframes, frames 1 to 3.
fn panorama_path(run: &Path, frame: u32) -> PathBuf {
    run.join("log").join(format!("pano_{frame:06}.png"))
}

/// Their ground-truth depth, `gt/depth/` beside the log's folder.
fn truth_path(run: &Path, frame: u32) -> PathBuf {
    run.join("gt/depth").join(format!("pano_{frame:06}.png"))
}

/// The synthetic run: ingest (a log of three 32 x 16 panoramas), sfm (3
/// images, 2 points, and the rig poses of its keyframes in poses.json: the
/// F faces' poses, since an F face looks along the panorama's z), colorize
/// (60 LiDAR points in the world frame), prism at n = 5 with the sweep
/// [2, 5] (subsets of the map), align with [`world_from_sfm`].
fn synthetic_run(run: &Path, decision: Decision) {
    let model = sfm_model();
    std::fs::create_dir_all(run.join("log")).unwrap();
    let mut frames = (Vec::new(), Vec::new());
    for frame in 1..=3u32 {
        let pano = case_image(32, 16, "smooth", 10 + frame as u64).unwrap();
        save_png(&panorama_path(run, frame), &pano).unwrap();
        frames.0.push(panorama_path(run, frame));
        frames.1.push(1_000_000_000 * frame as i64);
    }
    // Frame 0 is in the log but is no keyframe.
    let log = omnisplat::log::Log::assemble(
        &run.join("log"),
        "manifest",
        frames,
        (Vec::new(), Vec::new()),
        Se3::IDENTITY,
        run.join("log/calibration.json"),
    );
    let log = omnisplat::log::Log {
        frames: log
            .frames
            .into_iter()
            .map(|f| omnisplat::log::Frame {
                index: f.index + 1,
                ..f
            })
            .collect(),
        ..log
    };
    stage(run, "ingest", serde_json::json!({}), |dir| {
        let ingested = serde_json::json!({
            "log": log,
            "pairing": omnisplat::log::pairing::Pairing::default(),
            "scan_points": [],
        });
        std::fs::write(dir.join("log.json"), serde_json::to_vec(&ingested).unwrap()).unwrap();
        vec!["log.json".into()]
    });
    stage(run, "sfm", serde_json::json!({}), |dir| {
        colmap::write_binary(&dir.join("sparse/0"), &model).unwrap();
        std::fs::create_dir_all(dir.join("images")).unwrap();
        let mut outs = Vec::new();
        for (k, image) in model.images.values().enumerate() {
            let face = case_image(16, 16, "smooth", k as u64).unwrap();
            save_png(&dir.join("images").join(&image.name), &face).unwrap();
            outs.push(format!("images/{}", image.name));
        }
        let poses: Vec<serde_json::Value> = model
            .images
            .values()
            .map(|image| {
                serde_json::json!({
                    "keyframe": image.id - 1,
                    "frame": format!("{:06}", image.id),
                    "timestamp_ns": 1_000_000_000i64 * image.id as i64,
                    "T_rig_sfm": image.cam_from_world,
                })
            })
            .collect();
        std::fs::write(dir.join("poses.json"), serde_json::to_vec(&poses).unwrap()).unwrap();
        outs.push("poses.json".into());
        outs
    });
    let (sfm_points, rgb) = lidar_in_sfm();
    let s = world_from_sfm();
    let world: Vec<DVec3> = sfm_points.iter().map(|p| s.transform_point(*p)).collect();
    // The dense map's voxel, which fuse hands the trainer as the LiDAR
    // points' spacing.
    stage(
        run,
        "lidar-map",
        serde_json::json!({"dense_map": {"voxel_m": 0.05}}),
        |_| Vec::new(),
    );
    // The log's ground-truth depth of each panorama (a synthetic log's).
    std::fs::create_dir_all(run.join("gt/depth")).unwrap();
    for frame in 1..=3u32 {
        let d: Vec<f32> = (0..32 * 16)
            .map(|i| 1.0 + (i + frame) as f32 * 0.01)
            .collect();
        omnisplat::splat::depth::truth_png(&d, 32, 16)
            .save(truth_path(run, frame))
            .unwrap();
    }
    stage(run, "colorize", serde_json::json!({}), |dir| {
        write_scan(
            &dir.join("coloured_map.ply"),
            &cloud(&world, &rgb),
            ScanFormat::Ply,
        )
        .unwrap();
        vec!["coloured_map.ply".into()]
    });
    stage(
        run,
        "prism",
        serde_json::json!({"n": 5, "sweep": [2, 5]}),
        |dir| {
            // Not PRISM's selection, only subsets of the map of known size.
            write_scan(
                &dir.join("prism.ply"),
                &cloud(&world[..20], &rgb[..20]),
                ScanFormat::Ply,
            )
            .unwrap();
            write_scan(
                &dir.join("prism_n2.ply"),
                &cloud(&world[..8], &rgb[..8]),
                ScanFormat::Ply,
            )
            .unwrap();
            write_scan(
                &dir.join("prism_n5.ply"),
                &cloud(&world[..20], &rgb[..20]),
                ScanFormat::Ply,
            )
            .unwrap();
            vec![
                "prism.ply".into(),
                "prism_n2.ply".into(),
                "prism_n5.ply".into(),
            ]
        },
    );
    stage(run, "align", serde_json::json!({}), |dir| {
        write_alignment(
            dir,
            &Alignment {
                world_from_sfm: s,
                decision,
                lidar_reinforcement: decision.lidar_reinforcement(),
                reason: format!("synthetic: {decision:?}"),
            },
        );
        vec![ALIGNMENT_FILE.into()]
    });
}

fn fuse_into(
    compute: &Compute,
    run: &Path,
    dir: &Path,
    params: FuseParams,
) -> omnisplat::Result<StageRecord> {
    let stage = FuseStage { params };
    run_stage(&Context::new(compute, run), &stage, dir, Reuse::Never).map(|o| o.record)
}

/// The exact header the original 3DGS `save_ply` writes (through plyfile)
/// at SH degree 3, spelled out here rather than taken from the writer.
fn expected_header(n: usize) -> String {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for p in [
        "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2",
    ] {
        h += &format!("property float {p}\n");
    }
    for i in 0..45 {
        h += &format!("property float f_rest_{i}\n");
    }
    for p in [
        "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
    ] {
        h += &format!("property float {p}\n");
    }
    h + "end_header\n"
}

/// init.ply as rows of 62 little-endian floats, checked against the header.
fn ply_rows(path: &Path, n: usize) -> Vec<[f32; 62]> {
    let bytes = std::fs::read(path).unwrap();
    let head = expected_header(n);
    assert_eq!(
        std::str::from_utf8(&bytes[..head.len()]).unwrap(),
        head,
        "{}",
        path.display()
    );
    let body = &bytes[head.len()..];
    assert_eq!(body.len(), n * 62 * 4, "{}", path.display());
    body.chunks_exact(62 * 4)
        .map(|row| {
            let mut r = [0f32; 62];
            for (k, v) in row.chunks_exact(4).enumerate() {
                r[k] = f32::from_le_bytes(v.try_into().unwrap());
            }
            r
        })
        .collect()
}

/// ln sqrt(mean squared distance to the three nearest others), by brute force.
fn brute_log_scale(points: &[[f32; 3]], i: usize) -> f32 {
    let mut d: Vec<f32> = (0..points.len())
        .filter(|&j| j != i)
        .map(|j| (0..3).map(|a| (points[i][a] - points[j][a]).powi(2)).sum())
        .collect();
    d.sort_by(f32::total_cmp);
    let m = d.len().min(3);
    (d[..m].iter().sum::<f32>() / m as f32)
        .max(1e-7)
        .sqrt()
        .ln()
}

#[test]
fn each_variant_is_a_colmap_dataset_with_the_lidar_in_the_sfm_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    synthetic_run(&run, Decision::Icp);
    let dir = run.join("fuse");
    let record = fuse_into(&Compute::Cpu, &run, &dir, FuseParams::default()).unwrap();

    // Every n the prism stage wrote, in its order (n, then the sweep).
    let rows = fuse::read_table(&dir).unwrap();
    let table: Vec<(&str, Option<u32>, u64, u64)> = rows
        .iter()
        .map(|r| (r.variant.as_str(), r.prism_n, r.points_sfm, r.points_lidar))
        .collect();
    assert_eq!(
        table,
        [
            ("vanilla", None, 2, 0),
            ("no-prism", None, 2, 60),
            ("ours_n5", Some(5), 2, 20),
            ("ours_n2", Some(2), 2, 8),
        ]
    );
    assert_eq!(record.counts["variants"], 4);
    assert_eq!(record.counts["no-prism_points_lidar"], 60);
    assert_eq!(record.counts["ours_n2_points_lidar"], 8);
    assert_eq!(record.counts["lidar_reinforcement"], true);
    assert_eq!(record.counts["gate_decision"], "icp");
    // Hard links on one file system (a temp folder): 3 faces, 3 panoramas,
    // their 3 ground-truth depths and the LiDAR points x 4 datasets.
    assert_eq!(record.counts["images_linked"], 40);
    assert_eq!(record.counts["truth_depth_panoramas"], 3);
    assert_eq!(record.counts["lidar_depth_points"], 60);
    assert_eq!(record.counts["panoramas"], 3);
    assert_eq!(record.counts["images_copied"], 0);
    let md = std::fs::read_to_string(dir.join("fusion.md")).unwrap();
    assert!(md.contains("| ours_n2 | 2 | 2 | 8 |"), "{md}");

    let sfm = sfm_model();
    let (lidar, lidar_rgb) = lidar_in_sfm();
    for r in &rows {
        let data = dir.join(&r.dataset);
        assert_eq!(
            std::fs::metadata(data.join("init.ply")).unwrap().len(),
            r.ply_bytes
        );
        assert_eq!(
            record.counts[&format!("{}_ply_bytes", r.variant)],
            r.ply_bytes
        );
        // Cameras and images unchanged; points: the SfM's, then the LiDAR's.
        let m = colmap::read(&data.join("sparse/0")).unwrap();
        assert_eq!(m.cameras, sfm.cameras);
        assert_eq!(m.images, sfm.images);
        let points: Vec<&Point3D> = m.points.values().collect();
        assert_eq!(points.len() as u64, r.points_sfm + r.points_lidar);
        assert_eq!(points[..2], sfm.points.values().collect::<Vec<_>>()[..]);
        for (k, p) in points[2..].iter().enumerate() {
            // The world point taken back through S_world_sfm⁻¹ (the PLY
            // stores f32 world coordinates, scaled by 1 / 2.5 here).
            assert!(
                (p.xyz - lidar[k]).length() < 1e-5,
                "{}: point {k} at {:?}, want {:?}",
                r.variant,
                p.xyz,
                lidar[k]
            );
            assert_eq!(p.rgb, lidar_rgb[k]);
            assert!(p.track.is_empty() && p.error == fuse::LIDAR_POINT_ERROR);
            assert!(p.id > 12);
        }
        // Images: plain files with the sfm stage's bytes.
        for image in sfm.images.values() {
            let f = data.join("images").join(&image.name);
            assert!(std::fs::symlink_metadata(&f).unwrap().file_type().is_file());
            assert_eq!(
                std::fs::read(&f).unwrap(),
                std::fs::read(run.join("sfm/images").join(&image.name)).unwrap()
            );
        }

        // init.ply, read independently of the reader: the fused points in
        // model order, the original create_from_pcd's values.
        let xyz: Vec<[f32; 3]> = points.iter().map(|p| p.xyz.as_vec3().to_array()).collect();
        let ply = ply_rows(&data.join("init.ply"), xyz.len());
        for (i, row) in ply.iter().enumerate() {
            assert_eq!(row[..3], xyz[i], "{} {i}", r.variant);
            assert_eq!(row[3..6], [0.0; 3]);
            for c in 0..3 {
                let want = (points[i].rgb[c] as f64 / 255.0 - 0.5) / 0.28209479177387814;
                assert!((row[6 + c] as f64 - want).abs() < 1e-6);
            }
            assert!(row[9..54].iter().all(|&v| v == 0.0));
            assert!((row[54] as f64 - (0.1f64 / 0.9).ln()).abs() < 1e-6);
            let s = brute_log_scale(&xyz, i);
            for a in 0..3 {
                assert!(
                    (row[55 + a] - s).abs() < 1e-5,
                    "{} {i}: {} vs {s}",
                    r.variant,
                    row[55 + a]
                );
            }
            assert_eq!(row[58..62], [1.0, 0.0, 0.0, 0.0]);
        }

        // COLMAP's own reader loads the dataset with the fused points.
        let script = r#"
import sys, pycolmap
r = pycolmap.Reconstruction(sys.argv[1])
ids = sorted(r.points3D.keys())
last = r.points3D[ids[-1]]
print(len(r.cameras), len(r.images), len(ids), sum(1 for i in ids if r.points3D[i].track.length() == 0),
      " ".join("%.6f" % v for v in last.xyz), r.points3D[ids[0]].track.length())
"#;
        if let Some(text) = common::pycolmap("fuse datasets", script, &data.join("sparse/0")) {
            let f: Vec<&str> = text.split_whitespace().collect();
            let n = (r.points_sfm + r.points_lidar).to_string();
            let lidar_n = r.points_lidar.to_string();
            assert_eq!(
                f[..4],
                ["1", "3", n.as_str(), lidar_n.as_str()],
                "{}: {text}",
                r.variant
            );
            assert_eq!(f[7], "3", "{text}");
            let last: Vec<f64> = f[4..7].iter().map(|v| v.parse().unwrap()).collect();
            let want = points.last().unwrap().xyz;
            assert!(
                (DVec3::new(last[0], last[1], last[2]) - want).length() < 1e-5,
                "{text}"
            );
        }
    }

    // A fuse asking for some n only; an n the prism stage never wrote is refused.
    let some = fuse_into(
        &Compute::Cpu,
        &run,
        &tmp.path().join("fuse-some"),
        FuseStage::new(2, &[]).params,
    )
    .unwrap();
    assert_eq!(some.counts["variants"], 3);
    let e = fuse_into(
        &Compute::Cpu,
        &run,
        &tmp.path().join("fuse-7"),
        FuseStage::new(7, &[]).params,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("prism") && e.contains("stage.json") && e.contains("n = 7"),
        "{e}"
    );
    assert!(!tmp.path().join("fuse-7").exists() && !tmp.path().join("fuse-7.partial").exists());

    // Unchanged upstream: reused.
    let again = run_stage(
        &Context::new(&Compute::Cpu, &run),
        &FuseStage::default(),
        &dir,
        Reuse::IfUpToDate,
    )
    .unwrap();
    assert_eq!(again.status, Status::UpToDate);
}

#[test]
fn each_variant_is_also_a_panorama_dataset_posed_as_its_front_faces() {
    use omnisplat::splat::erp_dataset::{self, Panoramas};
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    synthetic_run(&run, Decision::Icp);
    let dir = run.join("fuse");
    fuse_into(&Compute::Cpu, &run, &dir, FuseParams::default()).unwrap();
    let sfm = sfm_model();
    for r in fuse::read_table(&dir).unwrap() {
        let data = dir.join(&r.dataset);
        let set = Panoramas::read(&data).unwrap();
        let names: Vec<&str> = set.frames.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["000001.png", "000002.png", "000003.png"],
            "{}",
            r.variant
        );
        for (f, image) in set.frames.iter().zip(sfm.images.values()) {
            assert_eq!(f.frame, image.id as u64);
            assert_eq!((f.width, f.height), (32, 16));
            assert_eq!(f.timestamp_ns, Some(1_000_000_000 * image.id as i64));
            // An F face looks along the panorama's z: its pose is the rig's.
            let (a, b) = (f.cam_from_world, image.cam_from_world);
            assert!(
                a.rotation.dot(b.rotation).abs() > 1.0 - 1e-12,
                "{a:?} {b:?}"
            );
            assert!((a.translation - b.translation).length() < 1e-12);
            assert_eq!(
                std::fs::read(data.join("panoramas").join(&f.name)).unwrap(),
                std::fs::read(panorama_path(&run, f.frame as u32)).unwrap()
            );
        }
        // What the trainer reads: ERP cameras of the panoramas' size and
        // the listed poses, and the dataset's fused points.
        let d = erp_dataset::load(&data, 1, 0.0).unwrap();
        assert_eq!(d.views.len(), 3);
        assert_eq!(d.points.len() as u64, r.points_sfm + r.points_lidar);
        for (v, image) in d.views.iter().zip(sfm.images.values()) {
            assert_eq!(v.camera.model, omnisplat::splat::CameraModel::Equirect);
            assert_eq!((v.camera.width, v.camera.height), (32, 16));
            let c = image.cam_from_world.inverse().translation;
            let got = v.camera.centre();
            assert!((DVec3::new(got[0] as f64, got[1] as f64, got[2] as f64) - c).length() < 1e-5);
        }
        // Halved, and cropped 45° above the nadir: 16 columns, 6 of 8 rows.
        let d = erp_dataset::load(&data, 2, 45.0).unwrap();
        assert!(d
            .views
            .iter()
            .all(|v| (v.camera.width, v.camera.height) == (16, 6) && v.image.len() == 3 * 16 * 6));
        // The same pixels as the uncropped rows.
        let full = erp_dataset::load(&data, 2, 0.0).unwrap();
        assert_eq!(d.views[1].image[..], full.views[1].image[..3 * 16 * 6]);
        assert!(erp_dataset::load(&data, 3, 0.0)
            .unwrap_err()
            .to_string()
            .contains("cannot be downscaled by 3"));
        // Depth: the unit in metres, the whole map in the model's frame as
        // LiDAR targets (spacing: the map's voxel in model units), and the
        // log's ground truth of each panorama.
        use omnisplat::splat::depth::{DepthIndex, LIDAR_POINTS_FILE};
        let index = DepthIndex::read(&data).unwrap().expect("depth.json");
        assert_eq!(index.metres_per_unit, world_from_sfm().scale);
        let lidar = index.lidar.expect("LiDAR points");
        assert_eq!(lidar.points, LIDAR_POINTS_FILE);
        assert!((lidar.point_spacing - 0.05 / 2.5).abs() < 1e-12);
        let (want, _) = lidar_in_sfm();
        assert_eq!(lidar.points_count, want.len() as u64);
        let got = omnisplat::io::pointcloud::read_scan(&data.join(LIDAR_POINTS_FILE))
            .unwrap()
            .cloud
            .points;
        for (g, w) in got.iter().zip(&want) {
            let g = DVec3::new(g[0] as f64, g[1] as f64, g[2] as f64);
            assert!((g - *w).length() < 1e-5, "{g} vs {w}");
        }
        assert!(index.truth.is_some());
        for frame in 1..=3u32 {
            assert_eq!(
                std::fs::read(data.join("depth_gt").join(format!("{frame:06}.png"))).unwrap(),
                std::fs::read(truth_path(&run, frame)).unwrap()
            );
        }
        // What the trainer makes of them: targets on the panoramas, truth
        // in model units (metres / 2.5).
        let mut d = erp_dataset::load(&data, 1, 0.0).unwrap();
        let s = d
            .attach_lidar_depth(&omnisplat::splat::depth::SparseDepthParams::default())
            .unwrap();
        assert_eq!(s.points, want.len() as u64);
        assert!(d.views.iter().any(|v| v.depth.as_ref().unwrap().count > 0));
        assert_eq!(d.attach_truth_depth(1).unwrap(), Some(2.5));
        let t = d.views[0].truth_depth.as_ref().unwrap();
        assert!((t[0] - 1.01 / 2.5).abs() < 1e-3, "{}", t[0]);
    }
}

#[test]
fn gpu_and_cpu_write_the_same_init_ply() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    synthetic_run(&run, Decision::Global);
    let mut plys: Vec<Vec<u8>> = Vec::new();
    for (k, compute) in common::all_devices("fuse init.ply").iter().enumerate() {
        let dir = tmp.path().join(format!("fuse-{k}"));
        fuse_into(compute, &run, &dir, FuseParams::default()).unwrap();
        plys.push(std::fs::read(dir.join("no-prism/init.ply")).unwrap());
    }
    assert!(plys.windows(2).all(|w| w[0] == w[1]));
}

#[test]
fn gate_off_writes_only_vanilla_and_records_the_decision() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    synthetic_run(&run, Decision::Vanilla);
    // The LiDAR is not read at all when the gate turned it off.
    std::fs::write(run.join("colorize/coloured_map.ply"), b"not a ply").unwrap();
    let dir = run.join("fuse");
    let record = fuse_into(&Compute::Cpu, &run, &dir, FuseParams::default()).unwrap();
    assert_eq!(record.counts["lidar_reinforcement"], false);
    assert_eq!(record.counts["gate_decision"], "vanilla");
    assert_eq!(record.counts["gate_reason"], "synthetic: Vanilla");
    assert_eq!(record.counts["variants"], 1);
    assert!(record
        .warnings
        .iter()
        .any(|w| w.contains("LiDAR reinforcement is off")));
    let names: Vec<String> = fuse::read_table(&dir)
        .unwrap()
        .into_iter()
        .map(|r| r.variant)
        .collect();
    assert_eq!(names, ["vanilla"]);
    assert!(dir.join("vanilla/init.ply").is_file());
    assert!(!dir.join("no-prism").exists() && !dir.join("ours_n5").exists());
    // No LiDAR, so no depth targets; the unit in metres is still there.
    let index = omnisplat::splat::depth::DepthIndex::read(&dir.join("vanilla"))
        .unwrap()
        .unwrap();
    assert!(index.lidar.is_none() && !dir.join("vanilla/lidar_depth.ply").exists());
    let md = std::fs::read_to_string(dir.join("fusion.md")).unwrap();
    assert!(md.contains("off: only the vanilla dataset"), "{md}");
}

#[test]
fn bad_input_names_the_file_and_leaves_no_folder() {
    let tmp = tempfile::tempdir().unwrap();
    type Spoil = fn(&Path);
    let cases: [(&str, Spoil, &str); 7] = [
        (
            "missing alignment",
            |run| std::fs::remove_file(run.join("align").join(ALIGNMENT_FILE)).unwrap(),
            "alignment.json: missing",
        ),
        (
            "corrupt alignment",
            |run| {
                std::fs::write(
                    run.join("align").join(ALIGNMENT_FILE),
                    b"{\"world_from_sfm\": ",
                )
                .unwrap()
            },
            "alignment.json: not an alignment",
        ),
        (
            "empty LiDAR",
            |run| {
                write_scan(
                    &run.join("colorize/coloured_map.ply"),
                    &cloud(&[], &[]),
                    ScanFormat::Ply,
                )
                .unwrap()
            },
            "coloured_map.ply: the LiDAR cloud has no points",
        ),
        (
            "colourless LiDAR",
            |run| {
                let p = PointCloud {
                    points: vec![[1.0, 2.0, 3.0]],
                    ..Default::default()
                };
                write_scan(&run.join("prism/prism_n2.ply"), &p, ScanFormat::Ply).unwrap()
            },
            "prism_n2.ply: the LiDAR cloud has no colour",
        ),
        (
            "missing image",
            |run| std::fs::remove_file(run.join("sfm/images/frame_002_F.png")).unwrap(),
            "frame_002_F.png: image frame_002_F.png of the SfM model is missing",
        ),
        (
            "panorama not 2:1",
            |run| {
                let bad = case_image(30, 16, "smooth", 3).unwrap();
                save_png(&panorama_path(run, 2), &bad).unwrap()
            },
            "pano_000002.png: the panorama is 30x16: not a 2:1 equirectangular image",
        ),
        (
            "keyframe not in the log",
            |run| {
                let path = run.join("sfm/poses.json");
                let text = std::fs::read_to_string(&path).unwrap();
                std::fs::write(&path, text.replace("\"000003\"", "\"000009\"")).unwrap()
            },
            "names frame '000009', which the ingested log does not have",
        ),
    ];
    for (k, (what, spoil, want)) in cases.into_iter().enumerate() {
        let run = tmp.path().join(format!("run{k}"));
        synthetic_run(&run, Decision::Icp);
        spoil(&run);
        let e = fuse_into(
            &Compute::Cpu,
            &run,
            &run.join("fuse"),
            FuseParams::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains(want), "{what}: {e}");
        let left: Vec<PathBuf> = std::fs::read_dir(&run)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("fuse"))
            .collect();
        assert!(left.is_empty(), "{what}: left {left:?}");
    }
    // A missing align stage altogether names its stage.json.
    let run = tmp.path().join("run-no-align");
    synthetic_run(&run, Decision::Icp);
    std::fs::remove_dir_all(run.join("align")).unwrap();
    let e = fuse_into(
        &Compute::Cpu,
        &run,
        &run.join("fuse"),
        FuseParams::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("align") && e.contains("stage.json"), "{e}");
    let bad_degree = FuseParams {
        sh_degree: 4,
        ..Default::default()
    };
    let run = tmp.path().join("run0");
    assert!(
        fuse_into(&Compute::Cpu, &run, &run.join("fuse"), bad_degree)
            .unwrap_err()
            .to_string()
            .contains("SH degree 4")
    );
}

#[test]
fn the_fuse_subcommand_writes_the_datasets_and_then_is_up_to_date() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    synthetic_run(&run, Decision::Icp);
    let fuse = |extra: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_omnisplat"))
            .env("RUST_LOG", "warn")
            .args(["fuse", "--device", "cpu", "--run"])
            .arg(&run)
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned()
                + &String::from_utf8_lossy(&out.stderr),
        )
    };
    let (ok, text) = fuse(&["--prism-n", "2"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("ours_n2") && text.contains("no-prism") && !text.contains("ours_n5"),
        "{text}"
    );
    let (ok, text) = fuse(&["--prism-n", "2"]);
    assert!(ok && text.contains("up to date"), "{text}");
    let (ok, text) = fuse(&["--sh-degree", "9"]);
    assert!(!ok && text.contains("SH degree 9"), "{text}");
}

//! COLMAP sparse models: binary and text round trips, refusal of
//! non-pinhole cameras, truncated files, and loading by COLMAP's own reader
//! (pycolmap) when it is installed (`.ci/run` installs it and sets
//! OMNISPLAT_REQUIRE_PYCOLMAP=1, which turns its absence into a failure).

use std::collections::BTreeMap;
mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::io::colmap::{self, Camera, CameraModel, Image, Model, Point3D};

fn sample_model() -> Model {
    let mut m = Model::default();
    m.cameras.insert(
        1,
        Camera {
            id: 1,
            model: CameraModel::Pinhole,
            width: 64,
            height: 64,
            params: vec![32.0, 32.0, 32.0, 32.0],
        },
    );
    m.cameras.insert(
        2,
        Camera {
            id: 2,
            model: CameraModel::SimplePinhole,
            width: 100,
            height: 80,
            params: vec![70.5, 50.0, 40.0],
        },
    );
    let mut images = BTreeMap::new();
    for id in 1..=3u32 {
        let pose = Se3::new(
            DQuat::from_rotation_y(0.1 * id as f64),
            DVec3::new(id as f64, -0.5, 2.0),
        );
        images.insert(
            id,
            Image {
                id,
                camera_id: if id == 3 { 2 } else { 1 },
                name: format!("frame_{id:03}_F.png"),
                cam_from_world: pose,
                points2d: vec![
                    (10.5, 20.25, Some(7)),
                    (3.0, 4.0, None),
                    (11.0, 12.0, Some(9)),
                ],
            },
        );
    }
    m.images = images;
    m.points.insert(
        7,
        Point3D {
            id: 7,
            xyz: DVec3::new(0.5, 1.5, 3.25),
            rgb: [200, 10, 0],
            error: 0.75,
            track: vec![(1, 0), (2, 0), (3, 0)],
        },
    );
    m.points.insert(
        9,
        Point3D {
            id: 9,
            xyz: DVec3::new(-1.0, 0.0, 5.0),
            rgb: [1, 2, 3],
            error: 0.5,
            track: vec![(1, 2), (2, 2), (3, 2)],
        },
    );
    m
}

fn same(a: &Model, b: &Model) {
    assert_eq!(a.cameras, b.cameras);
    assert_eq!(a.points, b.points);
    assert_eq!(a.images.len(), b.images.len());
    for (k, ia) in &a.images {
        let ib = &b.images[k];
        assert_eq!(
            (ia.camera_id, &ia.name, &ia.points2d),
            (ib.camera_id, &ib.name, &ib.points2d)
        );
        assert!(
            ia.cam_from_world
                .rotation
                .angle_between(ib.cam_from_world.rotation)
                < 1e-12
        );
        assert!((ia.cam_from_world.translation - ib.cam_from_world.translation).length() < 1e-12);
    }
}

#[test]
fn binary_and_text_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let m = sample_model();
    colmap::write_binary(&dir.path().join("bin"), &m).unwrap();
    colmap::write_text(&dir.path().join("txt"), &m).unwrap();
    same(&m, &colmap::read(&dir.path().join("bin")).unwrap());
    same(&m, &colmap::read(&dir.path().join("txt")).unwrap());
}

#[test]
fn inconsistent_models_and_bad_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sample_model();
    m.points.get_mut(&7).unwrap().track.pop();
    assert!(
        colmap::write_binary(&dir.path().join("x"), &m).is_err(),
        "a broken track was written"
    );

    let m = sample_model();
    let bin = dir.path().join("bin");
    colmap::write_binary(&bin, &m).unwrap();
    // A radial-distortion camera is refused by name.
    let mut cams = std::fs::read(bin.join("cameras.bin")).unwrap();
    cams[12..16].copy_from_slice(&2i32.to_le_bytes()); // first camera's model id -> SIMPLE_RADIAL
    std::fs::write(bin.join("cameras.bin"), &cams).unwrap();
    let e = colmap::read(&bin).unwrap_err().to_string();
    assert!(
        e.contains("SIMPLE_RADIAL") && e.contains("cameras.bin"),
        "{e}"
    );
    // Every truncation of images.bin is an error naming it.
    colmap::write_binary(&bin, &m).unwrap();
    let images = std::fs::read(bin.join("images.bin")).unwrap();
    for cut in (0..images.len()).step_by(7) {
        std::fs::write(bin.join("images.bin"), &images[..cut]).unwrap();
        let e = colmap::read(&bin).unwrap_err().to_string();
        assert!(e.contains("images.bin"), "cut {cut}: {e}");
    }
    let txt = dir.path().join("txt");
    colmap::write_text(&txt, &m).unwrap();
    let t = std::fs::read_to_string(txt.join("cameras.txt"))
        .unwrap()
        .replace("PINHOLE 64", "OPENCV 64");
    std::fs::write(txt.join("cameras.txt"), t).unwrap();
    let e = colmap::read(&txt).unwrap_err().to_string();
    assert!(e.contains("OPENCV"), "{e}");
    assert!(colmap::read(dir.path()).is_err());
}

#[test]
fn pycolmap_reads_what_we_write() {
    let dir = tempfile::tempdir().unwrap();
    let m = sample_model();
    for (sub, write) in [
        (
            "bin",
            colmap::write_binary as fn(&std::path::Path, &Model) -> _,
        ),
        ("txt", colmap::write_text),
    ] {
        let d = dir.path().join(sub);
        write(&d, &m).unwrap();
        let script = r#"
import sys, pycolmap
r = pycolmap.Reconstruction(sys.argv[1])
im = r.images[2]
q = im.cam_from_world().rotation.quat  # x y z w
t = im.cam_from_world().translation
print(len(r.cameras), len(r.images), len(r.points3D), im.name, r.cameras[1].model.name,
      " ".join("%.12f" % v for v in list(q) + list(t)), len(r.points3D[7].track.elements))
"#;
        let Some(text) = common::pycolmap("pycolmap_reads_what_we_write", script, &d) else {
            return;
        };
        let f: Vec<&str> = text.split_whitespace().collect();
        assert_eq!(
            &f[..5],
            ["2", "3", "2", "frame_002_F.png", "PINHOLE"],
            "{text}"
        );
        let v: Vec<f64> = f[5..12].iter().map(|x| x.parse().unwrap()).collect();
        let want = m.images[&2].cam_from_world;
        let q = want.rotation;
        for (got, w) in v.iter().zip([
            q.x,
            q.y,
            q.z,
            q.w,
            want.translation.x,
            want.translation.y,
            want.translation.z,
        ]) {
            assert!(
                (got - w).abs() < 1e-9,
                "{sub}: pycolmap pose {v:?} vs ours {want:?}"
            );
        }
        assert_eq!(f[12], "3");
    }
}

//! ERP -> cubemap -> ERP: geometry of the exported cameras, round-trip
//! quality, seams, and bad input.

mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::cubemap::{Face, FaceCamera, FaceIntrinsics};
use omnisplat::geometry::erp;
use omnisplat::gpu::Compute;
use omnisplat::io::image::{psnr_rgb, save_png, unpack, PackedImage};
use omnisplat::kernels::conformance::case_image;
use omnisplat::kernels::cubemap_erp::cubemap_to_erp;
use omnisplat::kernels::erp_cubemap::{erp_to_cubemap, face_pixel_source, Filter};
use omnisplat::stages::cubemap::{run, CubemapParams};
use omnisplat::Error;

/// The ray of a face pixel through the *exported* camera (params + quaternion)
/// equals the ERP ray of the pixel the kernel samples, to < 1e-5 rad.
#[test]
fn exported_cameras_reproduce_the_sampled_erp_rays() {
    let (w, h) = (1024u32, 512u32);
    for size in [1u32, 7, 64, 255] {
        for face in Face::ALL {
            let cam = FaceCamera::new(face, size, String::new());
            let [fx, fy, cx, cy] = cam.params;
            let [qw, qx, qy, qz] = cam.q_pano_face_wxyz;
            let q = DQuat::from_xyzw(qx, qy, qz, qw);
            let step = (size / 9).max(1);
            let mut worst = 0.0f64;
            for j in (0..size).step_by(step as usize).chain([size - 1]) {
                for i in (0..size).step_by(step as usize).chain([size - 1]) {
                    // COLMAP pixel centre of index (i, j) is (i + 0.5, j + 0.5).
                    let cam_ray =
                        DVec3::new((i as f64 + 0.5 - cx) / fx, (j as f64 + 0.5 - cy) / fy, 1.0);
                    let exported = (q * cam_ray).normalize();
                    let (u, v) = face_pixel_source(w, h, face, size, i, j);
                    let sampled = erp::ray_from_pixel(u as f64, v as f64, w, h);
                    worst = worst.max(exported.angle_between(sampled));
                }
            }
            assert!(
                worst < 1e-5,
                "face {face:?} size {size}: ray error {worst:e} rad"
            );
        }
    }
}

#[test]
fn exported_quaternions_are_inverse_pairs_in_wxyz_order() {
    for face in Face::ALL {
        let cam = FaceCamera::new(face, 16, String::new());
        let [w, x, y, z] = cam.q_pano_face_wxyz;
        let q = DQuat::from_xyzw(x, y, z, w);
        let [w2, x2, y2, z2] = cam.q_face_pano_wxyz;
        let qi = DQuat::from_xyzw(x2, y2, z2, w2);
        assert!((q * qi).angle_between(DQuat::IDENTITY) < 1e-12);
        assert!(
            (q * DVec3::Z - face.forward()).length() < 1e-12,
            "{face:?} optical axis"
        );
        assert_eq!(cam.params, [8.0, 8.0, 8.0, 8.0]);
    }
}

#[test]
fn round_trip_of_a_smooth_panorama_keeps_40_db() {
    let erp_img = case_image(512, 256, "smooth", 1).unwrap();
    for compute in common::all_devices("round trip") {
        let faces = erp_to_cubemap(&compute, &erp_img, 128, Filter::Bilinear).unwrap();
        let back = cubemap_to_erp(&compute, &faces, 512, 256, Filter::Bilinear).unwrap();
        let psnr = psnr_rgb(&erp_img, &back);
        eprintln!(
            "{}: ERP 512x256 -> 6 x 128² -> ERP: PSNR {psnr:.2} dB",
            compute.device_name()
        );
        assert!(psnr >= 40.0, "{}: PSNR {psnr:.2} dB", compute.device_name());
    }
}

#[test]
fn round_trip_loses_quality_on_noise_so_the_psnr_check_can_fail() {
    // Guard for the test above: a white-noise panorama cannot survive
    // resampling at 40 dB, so a trivially passing metric would show here.
    let noise = case_image(256, 128, "random", 3).unwrap();
    let faces = erp_to_cubemap(&Compute::Cpu, &noise, 64, Filter::Bilinear).unwrap();
    let back = cubemap_to_erp(&Compute::Cpu, &faces, 256, 128, Filter::Bilinear).unwrap();
    assert!(psnr_rgb(&noise, &back) < 30.0);
}

/// Across every cube edge, the border pixels of the two faces that meet there
/// show the same colour (up to the one-pixel step between them).
#[test]
fn face_seams_agree() {
    let erp_img = case_image(1024, 512, "smooth", 2).unwrap();
    let n = 96u32;
    let k = FaceIntrinsics::new(n);
    for compute in common::all_devices("seams") {
        let faces = erp_to_cubemap(&compute, &erp_img, n, Filter::Bilinear).unwrap();
        let mut pairs = 0;
        let mut worst = 0u32;
        for face in Face::ALL {
            let r = face.rotation_pano_face();
            // Step just past each border pixel and find where that ray lands.
            let edges: Vec<(f64, f64)> = (0..n)
                .flat_map(|t| {
                    let t = t as f64;
                    let m = n as f64 - 1.0;
                    [(t, -1.0), (t, m + 1.0), (-1.0, t), (m + 1.0, t)]
                })
                .collect();
            for (i, j) in edges {
                let inside = (
                    i.clamp(0.0, n as f64 - 1.0) as u32,
                    j.clamp(0.0, n as f64 - 1.0) as u32,
                );
                let d = r * k.ray(i, j);
                let other = Face::for_direction(d);
                assert_ne!(other, face, "ray past the edge stays on {face:?}");
                let c = other.rotation_pano_face().transpose() * d;
                let (oi, oj) = k.project(c);
                assert!(
                    oi > -0.5 - 1e-6
                        && oi < n as f64 - 0.5 + 1e-6
                        && oj > -0.5 - 1e-6
                        && oj < n as f64 - 0.5 + 1e-6,
                    "{face:?}->{other:?} lands at ({oi}, {oj})"
                );
                let (oi, oj) = (
                    oi.round().clamp(0.0, n as f64 - 1.0) as u32,
                    oj.round().clamp(0.0, n as f64 - 1.0) as u32,
                );
                // The neighbour pixel must be on the other face's border.
                assert!(oi == 0 || oj == 0 || oi == n - 1 || oj == n - 1);
                let a = unpack(faces[face.index()].pixels[(inside.1 * n + inside.0) as usize]);
                let b = unpack(faces[other.index()].pixels[(oj * n + oi) as usize]);
                let diff = (0..3)
                    .map(|c| (a[c] as i32 - b[c] as i32).unsigned_abs())
                    .max()
                    .unwrap();
                worst = worst.max(diff);
                pairs += 1;
            }
        }
        assert_eq!(pairs, 6 * 4 * n);
        eprintln!("{}: worst seam colour step {worst}", compute.device_name());
        assert!(
            worst <= 4,
            "{}: seam colour jump {worst}",
            compute.device_name()
        );
    }
}

#[test]
fn bad_shapes_are_clear_errors() {
    let not_2_1 = PackedImage::new(30, 20, vec![0; 600]);
    let err = erp_to_cubemap(&Compute::Cpu, &not_2_1, 8, Filter::Bilinear).unwrap_err();
    assert!(err.to_string().contains("2:1"), "{err}");
    let ok = PackedImage::new(32, 16, vec![0; 512]);
    let err = erp_to_cubemap(&Compute::Cpu, &ok, 0, Filter::Bilinear).unwrap_err();
    assert!(err.to_string().contains("face size"), "{err}");
    let err = erp_to_cubemap(&Compute::Cpu, &ok, 1 << 20, Filter::Bilinear).unwrap_err();
    assert!(matches!(err, Error::OverLimit { .. }), "{err}");
    let empty = PackedImage::new(0, 0, vec![]);
    assert!(erp_to_cubemap(&Compute::Cpu, &empty, 4, Filter::Bilinear).is_err());
    let faces = vec![PackedImage::new(4, 4, vec![0; 16]); 6];
    assert!(cubemap_to_erp(&Compute::Cpu, &faces, 0, 0, Filter::Bilinear).is_err());
    assert!(cubemap_to_erp(&Compute::Cpu, &faces[..5], 8, 4, Filter::Bilinear).is_err());
    if let Some(gpu) = common::gpu_or_skip("over-limit face") {
        // A face larger than the device's texture limit is refused up front.
        let size = gpu.gpu().unwrap().limits().max_texture_dimension_2d + 1;
        let err = erp_to_cubemap(&gpu, &ok, size, Filter::Bilinear).unwrap_err();
        assert!(matches!(err, Error::OverLimit { .. }), "{err}");
    }
}

fn write_erp(dir: &std::path::Path, name: &str, w: u32, h: u32) -> std::path::PathBuf {
    let path = dir.join(name);
    save_png(&path, &case_image(w, h, "smooth", 5).unwrap()).unwrap();
    path
}

#[test]
fn stage_writes_faces_cameras_and_stage_json() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir(&input).unwrap();
    write_erp(&input, "a.png", 64, 32);
    write_erp(&input, "b.png", 64, 32);
    let out = dir.path().join("out");
    let params = CubemapParams {
        input: input.clone(),
        face_size: None,
        filter: Filter::Nearest,
    };
    let record = run(&Compute::Cpu, &params, &out).unwrap();
    assert_eq!(record.counts["frames"], 2);
    for frame in ["a", "b"] {
        for f in Face::ALL {
            let img = image::open(out.join(format!("{frame}_{}.png", f.letter()))).unwrap();
            assert_eq!((img.width(), img.height()), (16, 16));
        }
    }
    let cams: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("cameras.json")).unwrap()).unwrap();
    assert_eq!(cams["frames"][1]["faces"][3]["file"], "b_L.png");
    assert_eq!(cams["frames"][0]["faces"][0]["model"], "PINHOLE");
    let stage: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("stage.json")).unwrap()).unwrap();
    assert_eq!(stage["counts"]["faces"], 12);
    // Same input, same bytes.
    let first = std::fs::read(out.join("a_U.png")).unwrap();
    run(&Compute::Cpu, &params, &out).unwrap();
    assert_eq!(first, std::fs::read(out.join("a_U.png")).unwrap());
}

#[test]
fn bad_inputs_fail_before_any_face_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    std::fs::create_dir(&input).unwrap();
    write_erp(&input, "a_good.png", 64, 32);
    std::fs::write(
        input.join("b_corrupt.png"),
        b"\x89PNG\r\n\x1a\nthis is not a png",
    )
    .unwrap();
    let out = dir.path().join("out");
    let params = CubemapParams {
        input: input.clone(),
        face_size: None,
        filter: Filter::Bilinear,
    };
    let err = run(&Compute::Cpu, &params, &out).unwrap_err().to_string();
    assert!(err.contains("b_corrupt.png"), "{err}");
    assert!(
        !out.join("a_good_F.png").exists(),
        "a face was written before the bad input was found"
    );

    std::fs::remove_file(input.join("b_corrupt.png")).unwrap();
    write_erp(&input, "c_square.png", 32, 32);
    let err = run(&Compute::Cpu, &params, &out).unwrap_err().to_string();
    assert!(err.contains("c_square.png") && err.contains("2:1"), "{err}");

    // A truncated PNG: valid header, missing data.
    std::fs::remove_file(input.join("c_square.png")).unwrap();
    let good = std::fs::read(input.join("a_good.png")).unwrap();
    std::fs::write(input.join("d_truncated.png"), &good[..good.len() / 2]).unwrap();
    let err = run(&Compute::Cpu, &params, &out).unwrap_err().to_string();
    assert!(err.contains("d_truncated.png"), "{err}");
    assert!(!out.join("d_truncated_F.png").exists());

    let missing = CubemapParams {
        input: dir.path().join("nope"),
        ..params.clone()
    };
    let err = run(&Compute::Cpu, &missing, &out).unwrap_err().to_string();
    assert!(err.contains("nope"), "{err}");

    // An output folder that cannot be created (a file is in the way).
    std::fs::remove_file(input.join("d_truncated.png")).unwrap();
    let blocked = dir.path().join("blocked");
    std::fs::write(&blocked, b"").unwrap();
    let err = run(&Compute::Cpu, &params, &blocked.join("sub"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("blocked"), "{err}");
}

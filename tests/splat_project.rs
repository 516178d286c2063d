//! The 3DGS projection (kernels `splat_project_fwd`, `splat_project_bwd`):
//! the backward reference against central finite differences of the
//! forward reference, closed forms, invariances, culling and input
//! checks, on the CPU and (where there is one) the GPU adapter. The GPU
//! against the references case by case is `tests/conformance.rs`.

#![allow(clippy::needless_range_loop)] // per-component checks read best indexed

mod common;

use omnisplat::kernels::splat_project_bwd::{
    self as bwd, project_backward, project_backward_reference,
};
use omnisplat::kernels::splat_project_fwd::cases::{
    case_camera, case_erp_camera, case_gaussians, Rng,
};
use omnisplat::kernels::splat_project_fwd::{
    self as fwd, project, project_one, project_reference, CameraF64,
};
use omnisplat::splat::math::SH_C0;
use omnisplat::splat::types::{
    sh_coeffs, Camera, CameraModel, Gaussians, Splat2d, Splat2dGrad, SH_REST,
};
use omnisplat::Error;

/// `loss = Σ grad · record` of Gaussian i, in f64 (the record's f64 values).
fn loss(g: &Gaussians, i: usize, cam: &CameraF64, deg: u32, grad: &Splat2dGrad) -> f64 {
    let Some(p) = project_one(g, i, cam, deg) else {
        return 0.0;
    };
    let dot = |a: &[f32], b: &[f64]| -> f64 { a.iter().zip(b).map(|(&x, &y)| x as f64 * y).sum() };
    dot(&grad.mean, &p.mean)
        + dot(&grad.conic, &p.conic)
        + dot(&grad.colour, &p.colour)
        + grad.opacity as f64 * p.opacity
        + grad.depth as f64 * p.depth
}

/// Floats per Gaussian of each group, in GROUP_NAMES order.
const GROUPS: [(&str, usize); 6] = [
    ("means", 3),
    ("log_scales", 3),
    ("quats", 4),
    ("opacity_logits", 1),
    ("sh_dc", 3),
    ("sh_rest", SH_REST),
];

fn param(g: &mut Gaussians, i: usize, group: usize, j: usize) -> &mut f32 {
    match group {
        0 => &mut g.means[i][j],
        1 => &mut g.log_scales[i][j],
        2 => &mut g.quats[i][j],
        3 => &mut g.opacity_logits[i],
        4 => &mut g.sh_dc[i][j],
        _ => &mut g.sh_rest[i * SH_REST + j],
    }
}

fn grads_of(seed: u64, n: usize) -> Vec<Splat2dGrad> {
    (0..n)
        .map(|i| {
            let mut r = Rng::new(seed, i as u64);
            let mut u = || r.uniform(-1.0, 1.0) as f32;
            Splat2dGrad {
                mean: [u(), u()],
                conic: [u() * 50.0, u() * 50.0, u() * 50.0],
                colour: [u(), u(), u()],
                opacity: u(),
                depth: u(),
            }
        })
        .collect()
}

/// Ordinary Gaussians, huge ones, tiny opaque ones and ones past the
/// Jacobian clamp (the `extremes` kinds 4, 5 and 7; for the
/// equirectangular camera the last are by the seam and near the poles):
/// all visible, none near a cull threshold or the colour clamp, so the
/// loss is smooth.
fn fd_gaussians(cam: &Camera, seed: u64) -> Gaussians {
    let random = case_gaussians("random", 24, seed, cam).unwrap();
    let extremes = case_gaussians("extremes", 8 * 6, seed, cam).unwrap();
    let mut g = random;
    for i in (0..extremes.len()).filter(|i| [4, 5, 7].contains(&(i % 8))) {
        g.means.push(extremes.means[i]);
        g.log_scales.push(extremes.log_scales[i]);
        g.quats.push(extremes.quats[i]);
        g.opacity_logits.push(extremes.opacity_logits[i]);
        g.sh_dc.push(extremes.sh_dc[i]);
        g.sh_rest
            .extend_from_slice(&extremes.sh_rest[i * SH_REST..(i + 1) * SH_REST]);
    }
    g
}

/// The backward reference is the derivative of the forward reference:
/// central differences of `Σ grad · record` (f64 records) in every
/// parameter of every Gaussian, at each SH degree. The step is 1e-4 of the
/// parameter's scale; the difference quotient uses the f32 values the
/// perturbed parameters actually took, so its error is the truncation
/// error, O(h²) ≈ 1e-8 relative (the loss is f64 throughout, so a small
/// step costs no precision). Tolerance: 1e-4 of the group's gradient
/// norm (plus 1e-9 for groups whose gradient is tiny), about 100 times
/// the truncation error and far below the error of any missing chain term.
#[test]
fn backward_reference_matches_central_differences_of_the_forward_reference() {
    let clamped_seen = backward_reference_against_differences(&case_camera());
    assert!(clamped_seen > 0, "the data reach the Jacobian clamp");
}

/// As above for the equirectangular camera: Gaussians all around, by the
/// ±180° seam and near the poles.
#[test]
fn erp_backward_reference_matches_central_differences_of_the_forward_reference() {
    let cam = case_erp_camera();
    assert_eq!(
        backward_reference_against_differences(&cam),
        0,
        "the equirectangular Jacobian is never clamped"
    );
    // The data do reach the seam and the poles' neighbourhood.
    let c = CameraF64::new(&cam);
    let g = fd_gaussians(&cam, 11);
    let (mut seam, mut polar) = (0, 0);
    for i in 0..g.len() {
        let p = project_one(&g, i, &c, 3).unwrap();
        seam += (p.mean[0] < 1.0 || p.mean[0] > cam.width as f64 - 1.0) as usize;
        polar += ((p.t[0].powi(2) + p.t[2].powi(2)).sqrt() < 0.25 * p.depth) as usize;
    }
    assert!(seam > 0 && polar > 0, "{seam} by the seam, {polar} polar");
}

/// The FD check of the test above on `cam`; returns how many Gaussians
/// had a clamped Jacobian.
fn backward_reference_against_differences(cam: &Camera) -> usize {
    let cam = *cam;
    let c = CameraF64::new(&cam);
    let mut clamped_seen = 0;
    // One record field at a time, so that a small chain term (the
    // Jacobian's, in a large splat's conic) is not hidden in the norm of a
    // large one (the mean's).
    let masks: [fn(&mut Splat2dGrad); 4] = [
        |g| {
            *g = Splat2dGrad {
                mean: g.mean,
                ..Default::default()
            }
        },
        |g| {
            *g = Splat2dGrad {
                conic: g.conic,
                ..Default::default()
            }
        },
        |g| {
            *g = Splat2dGrad {
                colour: g.colour,
                ..Default::default()
            }
        },
        |g| {
            *g = Splat2dGrad {
                opacity: g.opacity,
                ..Default::default()
            }
        },
    ];
    for (deg, mask) in (0..=3u32).flat_map(|d| masks.iter().map(move |m| (d, m))) {
        let g = fd_gaussians(&cam, 11 + deg as u64);
        let mut grads = grads_of(5 + deg as u64, g.len());
        grads.iter_mut().for_each(mask);
        let analytic = project_backward_reference(&g, &cam, deg, &grads);
        for i in 0..g.len() {
            let p = project_one(&g, i, &c, deg).expect("every FD Gaussian is visible");
            clamped_seen += p.clamped.iter().any(|&b| b) as usize;
            let mut work = g.clone();
            for (group, &(name, floats)) in GROUPS.iter().enumerate() {
                let mut an = vec![0.0f64; floats];
                let mut fd = vec![0.0f64; floats];
                let scale = match group {
                    // The quaternion's own size (norms far from 1 are in the data).
                    2 => g.quats[i]
                        .iter()
                        .map(|&x| (x as f64).powi(2))
                        .sum::<f64>()
                        .sqrt(),
                    _ => 1.0,
                };
                for j in 0..floats {
                    an[j] = *param(&mut analytic.clone(), i, group, j) as f64;
                    let x0 = *param(&mut work, i, group, j);
                    let h = 1e-4 * scale.max(x0.abs() as f64 * (group != 2) as u8 as f64);
                    let plus = (x0 as f64 + h) as f32;
                    let minus = (x0 as f64 - h) as f32;
                    *param(&mut work, i, group, j) = plus;
                    let lp = loss(&work, i, &c, deg, &grads[i]);
                    *param(&mut work, i, group, j) = minus;
                    let lm = loss(&work, i, &c, deg, &grads[i]);
                    *param(&mut work, i, group, j) = x0;
                    fd[j] = (lp - lm) / (plus as f64 - minus as f64);
                }
                let norm = an.iter().map(|x| x * x).sum::<f64>().sqrt();
                for j in 0..floats {
                    // Coefficients above the degree: exactly zero, and truly so.
                    if group == 5 && j / 3 + 1 >= sh_coeffs(deg) {
                        assert_eq!(an[j], 0.0, "degree {deg}: inactive {name}[{j}]");
                        assert_eq!(
                            fd[j], 0.0,
                            "degree {deg}: inactive {name}[{j}] moves the loss"
                        );
                        continue;
                    }
                    let err = (an[j] - fd[j]).abs();
                    assert!(
                        err <= 1e-4 * norm + 1e-9,
                        "degree {deg}, Gaussian {i}, {name}[{j}]: analytic {} vs central difference {} (group norm {norm:.3e})",
                        an[j],
                        fd[j]
                    );
                }
            }
        }
    }
    clamped_seen
}

fn identity_camera(f: f32) -> Camera {
    Camera {
        width: 64,
        height: 48,
        fx: f,
        fy: f,
        cx: 31.5,
        cy: 24.25,
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
        model: CameraModel::Pinhole,
    }
}

fn single(mean: [f32; 3], log_scale: f32, quat: [f32; 4], logit: f32, dc: [f32; 3]) -> Gaussians {
    Gaussians {
        means: vec![mean],
        log_scales: vec![[log_scale; 3]],
        quats: vec![quat],
        opacity_logits: vec![logit],
        sh_dc: vec![dc],
        sh_rest: vec![0.0; SH_REST],
    }
}

fn close(a: f32, b: f64, rel: f64) -> bool {
    (a as f64 - b).abs() <= rel * b.abs().max(1e-30)
}

/// An isotropic Gaussian on the optical axis: Σ2d = ((f σ / z)² + 0.3) I,
/// mean at the principal point, depth z, opacity the sigmoid, colour
/// C0 dc + 0.5 at degree 0, and the box of the 1/255 ellipse. Any
/// rotation gives the same record (isotropic). On every device.
#[test]
fn isotropic_gaussian_on_the_axis_has_the_closed_form_record() {
    let (f, z, sigma) = (60.0f32, 4.0f32, 0.25f32);
    let cam = identity_camera(f);
    let dc = [0.7, -0.2, -3.0];
    for compute in common::all_devices("isotropic closed form") {
        for quat in [[1.0, 0.0, 0.0, 0.0], [0.3, -0.8, 0.2, 0.4]] {
            let g = single([0.0, 0.0, z], sigma.ln(), quat, 1.5, dc);
            let s = project(&compute, &g, &cam, 0).unwrap()[0];
            let var = (f as f64 * sigma as f64 / z as f64).powi(2) + 0.3f32 as f64;
            let opacity = 1.0 / (1.0 + (-1.5f64).exp());
            let q_max = 2.0 * (opacity * 255.0).ln();
            let what = format!("{} quat {quat:?}: {s:?}", compute.device_name());
            assert!(
                close(s.mean[0], 31.5, 1e-6) && close(s.mean[1], 24.25, 1e-6),
                "{what}"
            );
            assert!(close(s.conic[0], 1.0 / var, 1e-5), "{what}");
            assert!(close(s.conic[2], 1.0 / var, 1e-5), "{what}");
            assert!(s.conic[1].abs() < 1e-5 / var as f32, "{what}");
            assert!(close(s.depth, z as f64, 1e-6), "{what}");
            assert!(close(s.opacity, opacity, 1e-6), "{what}");
            assert!(close(s.extent[0], (q_max * var).sqrt(), 1e-5), "{what}");
            assert!(close(s.extent[1], (q_max * var).sqrt(), 1e-5), "{what}");
            // Degree 0: C0 dc + 0.5, clamped at zero (the third channel).
            for ch in 0..3 {
                let want = (SH_C0 * dc[ch] as f64 + 0.5).max(0.0);
                assert!((s.colour[ch] as f64 - want).abs() < 1e-6, "{what}");
            }
            assert_eq!(s.colour[2], 0.0, "{what}");
        }
    }
}

/// Coefficients above the active degree are neither read nor given
/// gradients: changing them leaves the record and the other gradients,
/// and their gradient is exactly zero.
#[test]
fn coefficients_above_the_degree_are_ignored() {
    let cam = case_camera();
    let g = case_gaussians("random", 40, 3, &cam).unwrap();
    let grads = grads_of(1, g.len());
    for compute in common::all_devices("inactive SH") {
        for deg in 0..3u32 {
            let mut h = g.clone();
            let first = 3 * (sh_coeffs(deg) - 1);
            for i in 0..h.len() {
                for k in first..SH_REST {
                    h.sh_rest[i * SH_REST + k] += 7.0;
                }
            }
            let a = project(&compute, &g, &cam, deg).unwrap();
            let b = project(&compute, &h, &cam, deg).unwrap();
            assert_eq!(a, b, "{} degree {deg}", compute.device_name());
            let ga = project_backward(&compute, &g, &cam, deg, &grads).unwrap();
            let gb = project_backward(&compute, &h, &cam, deg, &grads).unwrap();
            assert_eq!(ga, gb, "{} degree {deg}", compute.device_name());
            for i in 0..g.len() {
                assert!(ga.sh_rest[i * SH_REST + first..(i + 1) * SH_REST]
                    .iter()
                    .all(|&x| x == 0.0));
            }
            // The active ones do get gradients.
            assert!(ga.sh_rest.iter().any(|&x| x != 0.0) || deg == 0);
        }
    }
}

/// q and 2q (and q / 1000) give the same record; the gradient of q is
/// orthogonal to q and scales as 1 / |q|.
#[test]
fn quaternion_scale_does_not_matter_and_its_gradient_is_orthogonal_to_it() {
    let cam = case_camera();
    let g = case_gaussians("random", 64, 9, &cam).unwrap();
    let grads = grads_of(2, g.len());
    for compute in common::all_devices("quaternion scale") {
        let base = project(&compute, &g, &cam, 3).unwrap();
        let gb = project_backward(&compute, &g, &cam, 3, &grads).unwrap();
        for factor in [2.0f32, 1e-3] {
            let mut h = g.clone();
            for q in h.quats.iter_mut() {
                *q = q.map(|c| c * factor);
            }
            let scaled = project(&compute, &h, &cam, 3).unwrap();
            let gs = project_backward(&compute, &h, &cam, 3, &grads).unwrap();
            for i in 0..g.len() {
                let what = format!("{} factor {factor}, Gaussian {i}", compute.device_name());
                if factor == 2.0 && matches!(compute, omnisplat::gpu::Compute::Cpu) {
                    // Exact powers of two normalise to the same bits in f64.
                    assert_eq!(scaled[i], base[i], "{what}");
                }
                let d = |a: &[f32], b: &[f32]| {
                    a.iter()
                        .zip(b)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0f32, f32::max)
                };
                assert!(
                    d(&scaled[i].conic, &base[i].conic) <= 1e-5 * d(&base[i].conic, &[0.0; 3]),
                    "{what}"
                );
                assert!(d(&scaled[i].mean, &base[i].mean) <= 1e-4, "{what}");
                let (q, dq) = (g.quats[i], gb.quats[i]);
                let nq = q.iter().map(|x| x * x).sum::<f32>().sqrt();
                let ndq = dq.iter().map(|x| x * x).sum::<f32>().sqrt();
                let along: f32 = q.iter().zip(&dq).map(|(a, b)| a * b).sum();
                assert!(ndq > 0.0, "{what}");
                assert!(along.abs() <= 1e-5 * nq * ndq, "{what}: q·dq = {along}");
                // d/dq of f(q / |q|) scales as 1 / |q|.
                for k in 0..4 {
                    let want = dq[k] / factor;
                    assert!(
                        (gs.quats[i][k] - want).abs() <= 1e-3 * ndq / factor,
                        "{what}: {} vs {want}",
                        gs.quats[i][k]
                    );
                }
            }
        }
    }
}

/// Behind the camera, past the far plane, outside the frustum, too faint,
/// a zero quaternion: all-zero records and all-zero gradients (from
/// non-zero record gradients), beside a visible one that is not culled.
#[test]
fn culled_gaussians_give_zero_records_and_zero_gradients() {
    let cam = identity_camera(50.0);
    let visible = ([0.1, -0.1, 3.0], 0.2f32.ln(), [1.0, 0.0, 0.0, 0.0], 0.0);
    let cases = [
        (
            "behind",
            ([0.0, 0.0, -2.0], 0.2f32.ln(), [1.0, 0.0, 0.0, 0.0], 0.0),
        ),
        (
            "before the near plane",
            ([0.0, 0.0, 0.005], -6.0, [1.0, 0.0, 0.0, 0.0], 0.0),
        ),
        (
            "beyond far",
            ([0.0, 0.0, 3e10], 0.2f32.ln(), [1.0, 0.0, 0.0, 0.0], 0.0),
        ),
        (
            "outside the frustum",
            ([30.0, 0.0, 3.0], 0.2f32.ln(), [1.0, 0.0, 0.0, 0.0], 0.0),
        ),
        (
            "below the image",
            ([0.0, 8.0, 3.0], 0.1f32.ln(), [1.0, 0.0, 0.0, 0.0], 0.0),
        ),
        (
            "too faint",
            ([0.0, 0.0, 3.0], 0.2f32.ln(), [1.0, 0.0, 0.0, 0.0], -6.0),
        ),
        (
            "zero quaternion",
            ([0.0, 0.0, 3.0], 0.2f32.ln(), [0.0; 4], 0.0),
        ),
    ];
    let mut g = Gaussians::default();
    for (_, (m, s, q, o)) in std::iter::once(&("visible", visible)).chain(cases.iter()) {
        g.means.push(*m);
        g.log_scales.push([*s; 3]);
        g.quats.push(*q);
        g.opacity_logits.push(*o);
        g.sh_dc.push([0.5, 0.5, 0.5]);
        g.sh_rest.extend_from_slice(&[0.1; SH_REST]);
    }
    let grads = grads_of(4, g.len());
    for compute in common::all_devices("culling") {
        let s = project(&compute, &g, &cam, 3).unwrap();
        let d = project_backward(&compute, &g, &cam, 3, &grads).unwrap();
        let name = compute.device_name();
        assert_ne!(s[0], Splat2d::default(), "{name}: the visible one");
        assert!(d.means[0] != [0.0; 3] && d.quats[0] != [0.0; 4], "{name}");
        for (k, (what, _)) in cases.iter().enumerate() {
            let i = k + 1;
            assert_eq!(s[i], Splat2d::default(), "{name}: {what}");
            assert_eq!(d.means[i], [0.0; 3], "{name}: {what}");
            assert_eq!(d.log_scales[i], [0.0; 3], "{name}: {what}");
            assert_eq!(d.quats[i], [0.0; 4], "{name}: {what}");
            assert_eq!(d.opacity_logits[i], 0.0, "{name}: {what}");
            assert_eq!(d.sh_dc[i], [0.0; 3], "{name}: {what}");
            assert!(
                d.sh_rest[i * SH_REST..(i + 1) * SH_REST]
                    .iter()
                    .all(|&x| x == 0.0),
                "{name}: {what}"
            );
        }
    }
}

/// Bad input is an InvalidArgument with a message, never a panic.
#[test]
fn bad_input_is_refused() {
    let cam = case_camera();
    let g = case_gaussians("random", 5, 1, &cam).unwrap();
    let grads = grads_of(1, 5);
    let invalid = |r: omnisplat::Result<Vec<Splat2d>>, what: &str| match r {
        Err(Error::InvalidArgument(m)) => assert!(!m.is_empty()),
        other => panic!("{what}: {other:?}"),
    };
    for compute in common::all_devices("bad input") {
        let mut nan = g.clone();
        nan.means[2][1] = f32::NAN;
        invalid(project(&compute, &nan, &cam, 3), "NaN mean");
        let mut inf = g.clone();
        inf.sh_rest[7] = f32::INFINITY;
        invalid(project(&compute, &inf, &cam, 3), "infinite SH");
        let mut short = g.clone();
        short.sh_rest.pop();
        invalid(project(&compute, &short, &cam, 3), "short sh_rest");
        let mut fewer = g.clone();
        fewer.quats.pop();
        invalid(project(&compute, &fewer, &cam, 3), "missing quaternion");
        invalid(project(&compute, &g, &cam, 4), "SH degree 4");
        for bad in [
            Camera { width: 0, ..cam },
            Camera { fx: -1.0, ..cam },
            Camera {
                fy: f32::NAN,
                ..cam
            },
            Camera {
                cx: f32::INFINITY,
                ..cam
            },
        ] {
            invalid(project(&compute, &g, &bad, 3), "bad camera");
            assert!(matches!(
                project_backward(&compute, &g, &bad, 3, &grads),
                Err(Error::InvalidArgument(_))
            ));
        }
        assert!(matches!(
            project_backward(&compute, &g, &cam, 3, &grads[..4]),
            Err(Error::InvalidArgument(_))
        ));
        let mut nan_grad = grads.clone();
        nan_grad[1].conic[2] = f32::NAN;
        assert!(matches!(
            project_backward(&compute, &g, &cam, 3, &nan_grad),
            Err(Error::InvalidArgument(_))
        ));
        // Empty is fine.
        let empty = Gaussians::default();
        assert!(project(&compute, &empty, &cam, 3).unwrap().is_empty());
        assert!(project_backward(&compute, &empty, &cam, 3, &[])
            .unwrap()
            .is_empty());
    }
}

/// The device gives the same bits run to run, and the CPU path is the
/// reference.
#[test]
fn results_are_deterministic_and_the_cpu_path_is_the_reference() {
    let cam = case_camera();
    let g = case_gaussians("extremes", 777, 21, &cam).unwrap();
    let grads = grads_of(8, g.len());
    let cpu = omnisplat::gpu::Compute::Cpu;
    assert_eq!(
        project(&cpu, &g, &cam, 3).unwrap(),
        project_reference(&g, &cam, 3)
    );
    assert_eq!(
        project_backward(&cpu, &g, &cam, 3, &grads).unwrap(),
        project_backward_reference(&g, &cam, 3, &grads)
    );
    if let Some(gpu) = common::gpu_or_skip("determinism") {
        let a = project(&gpu, &g, &cam, 3).unwrap();
        let b = project(&gpu, &g, &cam, 3).unwrap();
        assert_eq!(
            bytemuck::cast_slice::<_, u32>(&a),
            bytemuck::cast_slice::<_, u32>(&b)
        );
        let da = project_backward(&gpu, &g, &cam, 3, &grads).unwrap();
        let db = project_backward(&gpu, &g, &cam, 3, &grads).unwrap();
        assert_eq!(da, db);
    }
}

/// A folded dispatch of over 65,535 workgroups (2,097,153 Gaussians) for
/// both kernels, against the references on a sample, every output checked
/// for having been written. Needs 377 MB in one binding (the SH rest):
/// lavapipe binds 128 MiB, so there it says SKIPPED (the conformance specs
/// record the exemption).
#[test]
fn over_65535_workgroups_fold() {
    let Some(compute) = common::gpu_or_skip("folded projection") else {
        return;
    };
    let ctx = compute.gpu().unwrap().clone();
    let n = 65_536 * fwd::WG + 1;
    let need = n * SH_REST as u64 * 4;
    if ctx.binding_cap_bytes() < need {
        eprintln!(
            "SKIPPED: folded projection: {need} bytes of SH in one binding, {} binds at most {}",
            ctx.report().name,
            ctx.binding_cap_bytes()
        );
        return;
    }
    let cam = case_camera();
    let g = case_gaussians("extremes", n, 31, &cam).unwrap();
    let grads = grads_of(3, n as usize);
    let s = project(&compute, &g, &cam, 3).unwrap();
    let d = project_backward(&compute, &g, &cam, 3, &grads).unwrap();
    assert_eq!(s.len(), n as usize);
    let sentinel = 0xDEAD_BEEFu32;
    assert!(bytemuck::cast_slice::<_, u32>(&s)
        .iter()
        .all(|&w| w != sentinel));
    assert!(d.sh_rest.iter().all(|x| x.to_bits() != sentinel));
    let c = CameraF64::new(&cam);
    for i in (0..n as usize).step_by(997).chain([n as usize - 1]) {
        let want = project_one(&g, i, &c, 3)
            .map(|p| p.record())
            .unwrap_or_default();
        assert_eq!(
            s[i] == Splat2d::default(),
            want == Splat2d::default(),
            "Gaussian {i}"
        );
        assert!(
            (s[i].depth - want.depth).abs() <= 1e-5 * want.depth.abs(),
            "Gaussian {i}"
        );
        let gg = bwd::backward_one(&g, i, &c, 3, &grads[i]);
        let want_mean = gg.map(|x| x.mean).unwrap_or_default();
        let norm = want_mean.iter().map(|x| x * x).sum::<f64>().sqrt();
        for a in 0..3 {
            assert!(
                (d.means[i][a] as f64 - want_mean[a]).abs() <= 1e-3 * norm + 1e-30,
                "Gaussian {i}"
            );
        }
    }
}

#[test]
fn camera_interface_is_consistent_pixel_ray_jacobian_and_backward() {
    // The one interface the projection reaches the camera through: the ray
    // of a point's pixel points back at it, the Jacobian is the derivative
    // of the pixel where nothing is clamped, and the backward is the
    // gradient of a scalar of (pixel, J) by central differences, clamped
    // or not.
    let cam = CameraF64::new(&identity_camera(80.0));
    let points = [
        [0.3, -0.2, 2.0],
        [-0.05, 0.4, 0.7],
        [3.0, 0.1, 1.5],  // x/z = 2: clamped in x (lim = 1.3 · 64 / 160)
        [0.2, -5.0, 2.5], // clamped in y
    ];
    let (d_pixel, d_j) = ([0.7, -1.3], [[0.2, -0.4, 1.1], [0.9, 0.3, -0.6]]);
    let scalar = |t: [f64; 3]| {
        let p = cam.pixel(t);
        let (j, _) = cam.jacobian(t);
        let mut s = d_pixel[0] * p[0] + d_pixel[1] * p[1];
        for r in 0..2 {
            for c in 0..3 {
                s += d_j[r][c] * j[r][c];
            }
        }
        s
    };
    let mut clamped_seen = [false; 2];
    for t in points {
        let p = cam.pixel(t);
        let ray = cam.ray(p);
        for a in 0..3 {
            assert!(
                (ray[a] * t[2] - t[a]).abs() < 1e-12,
                "ray of {t:?}: {ray:?}"
            );
        }
        let (j, clamped) = cam.jacobian(t);
        clamped_seen[0] |= clamped[0];
        clamped_seen[1] |= clamped[1];
        let h = 1e-6;
        let grad = cam.backward(t, d_pixel, d_j);
        for a in 0..3 {
            let (mut up, mut down) = (t, t);
            up[a] += h;
            down[a] -= h;
            let fd = (scalar(up) - scalar(down)) / (2.0 * h);
            assert!(
                (grad[a] - fd).abs() <= 1e-6 * fd.abs().max(1.0),
                "d/dt{a} at {t:?}: backward {} vs differences {fd}",
                grad[a]
            );
            for r in 0..2 {
                let dp = (cam.pixel(up)[r] - cam.pixel(down)[r]) / (2.0 * h);
                if !clamped[r] {
                    assert!(
                        (j[r][a] - dp).abs() < 1e-6 * dp.abs().max(1.0),
                        "J[{r}][{a}]"
                    );
                }
            }
        }
    }
    assert_eq!(clamped_seen, [true, true], "both clamps exercised");
}

const IDENTITY: [[f32; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// The equirectangular camera's interface, as the pinhole's above: the ray
/// of a point's pixel points at it, the Jacobian is the derivative of the
/// pixel (entry by entry, central differences), and the backward is the
/// gradient of a scalar of (pixel, J). Points ahead, behind, up, down, by
/// the seam and near (not in) the polar caps.
#[test]
fn erp_camera_interface_is_consistent_pixel_ray_jacobian_and_backward() {
    let cam = CameraF64::new(&Camera::equirect(64, IDENTITY, [0.0; 3]));
    assert_eq!(cam.model, CameraModel::Equirect);
    let points = [
        [0.3, -0.2, 2.0],
        [-0.05, 0.4, 0.7],
        [3.0, 0.1, -1.5],    // behind and to the right
        [0.2, -5.0, 2.5],    // well up
        [0.03, 4.0, -0.04],  // 0.7° from the nadir
        [1e-3, 0.5, -2.0],   // just right of the seam (θ → π)
        [-1e-3, -0.5, -2.0], // just left of it (θ → -π)
    ];
    let (d_pixel, d_j) = ([0.7, -1.3], [[0.2, -0.4, 1.1], [0.9, 0.3, -0.6]]);
    let scalar = |t: [f64; 3]| {
        let p = cam.pixel(t);
        let (j, _) = cam.jacobian(t);
        let mut s = d_pixel[0] * p[0] + d_pixel[1] * p[1];
        for r in 0..2 {
            for c in 0..3 {
                s += d_j[r][c] * j[r][c];
            }
        }
        s
    };
    for t in points {
        assert!(cam.in_range(t), "{t:?}");
        let p = cam.pixel(t);
        assert!((0.0..cam.width).contains(&p[0]) && (0.0..=cam.height).contains(&p[1]));
        let ray = cam.ray(p);
        let rho = cam.depth(t);
        assert!((rho - (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt()).abs() < 1e-15);
        for a in 0..3 {
            assert!((ray[a] * rho - t[a]).abs() < 1e-12, "ray of {t:?}: {ray:?}");
        }
        let (j, clamped) = cam.jacobian(t);
        assert_eq!(clamped, [false; 2]);
        let h = 1e-6;
        let grad = cam.backward(t, d_pixel, d_j);
        for a in 0..3 {
            let (mut up, mut down) = (t, t);
            up[a] += h;
            down[a] -= h;
            let fd = (scalar(up) - scalar(down)) / (2.0 * h);
            assert!(
                (grad[a] - fd).abs() <= 1e-6 * fd.abs().max(1.0),
                "d/dt{a} at {t:?}: backward {} vs differences {fd}",
                grad[a]
            );
            for r in 0..2 {
                let dp = (cam.pixel(up)[r] - cam.pixel(down)[r]) / (2.0 * h);
                assert!(
                    (j[r][a] - dp).abs() < 1e-6 * dp.abs().max(1.0),
                    "J[{r}][{a}] at {t:?}: {} vs differences {dp}",
                    j[r][a]
                );
            }
        }
    }
    // The polar cap and the near distance are out of range.
    for t in [[0.0, -3.0, 0.0], [1e-4, 2.0, 1e-4], [0.0, 0.0, 0.005]] {
        assert!(!cam.in_range(t), "{t:?}");
    }
}

/// Where CONVENTIONS.md puts things: straight ahead (+z) is the centre
/// column, θ = 90° (+x) three quarters across, -x a quarter, up (-y) 45°
/// a quarter down, on the equator the middle row; the depth is the
/// distance; behind (-z) is on the seam, at x = 0 (in [0, W)). On every
/// device. And `erp_ray` of a pixel centre is `geometry::erp`'s ray of it
/// (CONVENTIONS' formula), whose pixel it is again.
#[test]
fn erp_gaussians_project_where_the_conventions_say() {
    let cam = Camera::equirect(64, IDENTITY, [0.0; 3]);
    let (w, h) = (cam.width as f64, cam.height as f64);
    let s45 = 5.0 * std::f32::consts::FRAC_1_SQRT_2;
    let cases: [([f32; 3], [f64; 2], f64); 6] = [
        ([0.0, 0.0, 5.0], [w / 2.0, h / 2.0], 5.0),
        ([5.0, 0.0, 0.0], [0.75 * w, h / 2.0], 5.0),
        ([-4.0, 0.0, 0.0], [0.25 * w, h / 2.0], 4.0),
        ([0.0, -s45, s45], [w / 2.0, 0.25 * h], 5.0),
        (
            [3.0, 0.0, 4.0],
            [
                w / 2.0 + w * 0.6435011087932844 / (2.0 * std::f64::consts::PI),
                h / 2.0,
            ],
            5.0,
        ),
        ([0.0, 0.0, -5.0], [0.0, h / 2.0], 5.0),
    ];
    let mut g = Gaussians::default();
    for (m, _, _) in &cases {
        g.means.push(*m);
        g.log_scales.push([0.05f32.ln(); 3]);
        g.quats.push([1.0, 0.0, 0.0, 0.0]);
        g.opacity_logits.push(1.0);
        g.sh_dc.push([0.5; 3]);
        g.sh_rest.extend_from_slice(&[0.0; SH_REST]);
    }
    for compute in common::all_devices("erp placement") {
        let s = project(&compute, &g, &cam, 0).unwrap();
        for (k, (m, want, depth)) in cases.iter().enumerate() {
            let what = format!("{} mean {m:?}: {:?}", compute.device_name(), s[k]);
            assert!((0.0..w as f32).contains(&s[k].mean[0]), "{what}");
            // Behind: on the seam, either side of it in f32.
            let dx = (s[k].mean[0] as f64 - want[0]).abs();
            assert!(dx.min(w - dx) < 1e-4, "{what}: want {want:?}");
            assert!((s[k].mean[1] as f64 - want[1]).abs() < 1e-4, "{what}");
            assert!((s[k].depth as f64 - depth).abs() < 1e-6 * depth, "{what}");
            // An isotropic Gaussian on the equator: the conic is the
            // inverse of ((W/2π σ/ρ)² + blur, (H/π σ/ρ)² + blur), W/2π = H/π.
            if m[1] == 0.0 {
                let var = (w / (2.0 * std::f64::consts::PI) * 0.05 / depth).powi(2) + 0.3;
                assert!(close(s[k].conic[0], 1.0 / var, 1e-5), "{what}");
                assert!(close(s[k].conic[2], 1.0 / var, 1e-5), "{what}");
                assert!(s[k].conic[1].abs() < 1e-5 / var as f32, "{what}");
            }
        }
    }
    let c = CameraF64::new(&cam);
    for (u, v) in [
        (0.0, 0.0),
        (31.5, 17.0),
        (63.0, 31.0),
        (100.25, 5.5),
        (127.0, 63.0),
    ] {
        let want = omnisplat::geometry::erp::ray_from_pixel(u, v, cam.width, cam.height);
        let ray = c.erp_ray([u + 0.5, v + 0.5]);
        assert!(
            (ray[0] - want.x).abs() < 1e-12
                && (ray[1] - want.y).abs() < 1e-12
                && (ray[2] - want.z).abs() < 1e-12,
            "pixel ({u}, {v}): {ray:?} vs {want:?}"
        );
        let back = c.erp_pixel(ray);
        assert!((back[0] - (u + 0.5)).abs() < 1e-9 && (back[1] - (v + 0.5)).abs() < 1e-9);
    }
}

/// Nothing is NaN at the ±180° seam or the poles: Gaussians exactly on the
/// seam, a hair either side of it, straddling it, and exactly at the
/// zenith and nadir (culled: zero records and zero gradients) give finite
/// records with means in [0, W) and finite gradients, on every device.
#[test]
fn erp_seam_and_poles_are_finite() {
    let cam = Camera::equirect(32, IDENTITY, [0.0; 3]);
    let w = cam.width as f32;
    let means: [[f32; 3]; 8] = [
        [0.0, 0.0, -3.0],    // on the seam
        [-0.0, 0.0, -3.0],   // on the seam, from the other side
        [1e-4, 0.2, -3.0],   // a hair right of it
        [-1e-4, -0.2, -3.0], // a hair left of it
        [0.05, 0.0, -2.0],   // straddling it (σ = 0.3)
        [0.0, -3.0, 0.0],    // the zenith
        [0.0, 3.0, 1e-6],    // the nadir
        [0.02, 3.0, 0.0],    // 0.4° from the nadir: visible
    ];
    let culled = [5, 6];
    let mut g = Gaussians::default();
    for (k, m) in means.iter().enumerate() {
        g.means.push(*m);
        g.log_scales
            .push([if k == 4 { 0.3f32.ln() } else { -3.0 }; 3]);
        g.quats.push([0.9, 0.1, -0.2, 0.3]);
        g.opacity_logits.push(2.0);
        g.sh_dc.push([0.4, 0.5, 0.6]);
        g.sh_rest.extend_from_slice(&[0.05; SH_REST]);
    }
    let grads = grads_of(6, g.len());
    for compute in common::all_devices("erp seam and poles") {
        let s = project(&compute, &g, &cam, 3).unwrap();
        let d = project_backward(&compute, &g, &cam, 3, &grads).unwrap();
        let name = compute.device_name();
        for k in 0..means.len() {
            let floats: &[f32] = bytemuck::cast_slice(std::slice::from_ref(&s[k]));
            assert!(
                floats.iter().all(|x| x.is_finite()),
                "{name} {k}: {:?}",
                s[k]
            );
            let gk = [&d.means[k][..], &d.log_scales[k], &d.quats[k], &d.sh_dc[k]];
            assert!(
                gk.iter().all(|v| v.iter().all(|x| x.is_finite())),
                "{name} {k}"
            );
            if culled.contains(&k) {
                assert_eq!(s[k], Splat2d::default(), "{name} {k}");
                assert_eq!(d.means[k], [0.0; 3], "{name} {k}");
                assert_eq!(d.quats[k], [0.0; 4], "{name} {k}");
            } else {
                assert_ne!(s[k], Splat2d::default(), "{name} {k}");
                assert!((0.0..w).contains(&s[k].mean[0]), "{name} {k}: {:?}", s[k]);
                assert!(d.means[k] != [0.0; 3], "{name} {k}");
            }
        }
        // A hair either side of the seam: the last and the first column.
        assert!(
            s[2].mean[0] > w - 0.01 && s[3].mean[0] < 0.01,
            "{name}: {:?} {:?}",
            s[2],
            s[3]
        );
    }
}

/// An equirectangular camera must be 2:1, or cropped above the nadir to
/// fewer rows (and its pose finite); its intrinsics are not used, so they
/// are not checked.
#[test]
fn erp_camera_must_be_two_to_one() {
    let cam = case_erp_camera();
    let g = case_gaussians("random", 5, 1, &cam).unwrap();
    for compute in common::all_devices("erp bad input") {
        for bad in [
            Camera { width: 255, ..cam },
            Camera { height: 129, ..cam },
            Camera {
                width: 0,
                height: 0,
                ..cam
            },
        ] {
            match project(&compute, &g, &bad, 3) {
                Err(Error::InvalidArgument(m)) => {
                    assert!(m.contains("2:1") || m.contains("positive"), "{m}")
                }
                other => panic!("{}x{}: {other:?}", bad.width, bad.height),
            }
        }
        let mut nan_pose = cam;
        nan_pose.translation[1] = f32::NAN;
        assert!(matches!(
            project(&compute, &g, &nan_pose, 3),
            Err(Error::InvalidArgument(_))
        ));
        let unused = Camera {
            fx: f32::NAN,
            cx: -1.0,
            ..cam
        };
        assert_eq!(
            project(&compute, &g, &unused, 3).unwrap(),
            project(&compute, &g, &cam, 3).unwrap()
        );
    }
}

/// An equirectangular view renders through the binning and rasterizer
/// (they work in pixels, wrapping across the seam: `tests/splat_seam.rs`
/// checks that side of it): a red Gaussian straight ahead lights
/// the centre of the image, a green one at θ = 90° the pixel three
/// quarters across, a blue one behind-left (θ = -170°) the pixels near the
/// left edge, and the image is finite everywhere. On every device.
#[test]
fn erp_view_renders_through_the_rasterizer() {
    let cam = Camera::equirect(64, IDENTITY, [0.0; 3]);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let angle = -170f32.to_radians();
    let means = [
        [0.0, 0.0, 4.0],
        [4.0, 0.0, 0.0],
        [4.0 * angle.sin(), 0.0, 4.0 * angle.cos()],
    ];
    // Colour max(C0 dc + 0.5, 0): 1 in the chosen channel, 0 in the others.
    let on = 0.5 / SH_C0 as f32;
    let mut g = Gaussians::default();
    for (k, m) in means.iter().enumerate() {
        g.means.push(*m);
        g.log_scales.push([0.1f32.ln(); 3]);
        g.quats.push([1.0, 0.0, 0.0, 0.0]);
        g.opacity_logits.push(4.0);
        let mut dc = [-on; 3];
        dc[k] = on;
        g.sh_dc.push(dc);
        g.sh_rest.extend_from_slice(&[0.0; SH_REST]);
    }
    let pixel = |image: &[f32], x: usize, y: usize| -> [f32; 3] {
        let o = 3 * (y * w + x);
        [image[o], image[o + 1], image[o + 2]]
    };
    for compute in common::all_devices("erp render") {
        let name = compute.device_name();
        let splats = project(&compute, &g, &cam, 0).unwrap();
        let out =
            omnisplat::kernels::splat_raster_fwd::rasterize(&compute, &splats, &cam, [0.0; 3])
                .unwrap();
        assert!(out.image.iter().all(|x| x.is_finite()), "{name}");
        // Pixel (x, y) is sampled at (x + 0.5, y + 0.5): the mean at
        // (W/2, H/2) is the corner of pixels W/2 - 1 and W/2.
        let (cx, cy) = (w / 2, h / 2);
        for (x, y, ch) in [(cx, cy, 0), (cx - 1, cy - 1, 0), (3 * w / 4, cy, 1)] {
            let p = pixel(&out.image, x, y);
            assert!(p[ch] > 0.5, "{name}: pixel ({x}, {y}) {p:?}");
            assert!(
                (0..3).all(|c| c == ch || p[c] < 0.05),
                "{name}: ({x}, {y}) {p:?}"
            );
        }
        // θ = -170°: px = W (10 / 360) = 3.6.
        let p = pixel(&out.image, 3, cy);
        assert!(p[2] > 0.5 && p[0] < 0.05 && p[1] < 0.05, "{name}: {p:?}");
        // Nothing lit a quarter across (θ = -90°): no Gaussian there.
        assert!(
            pixel(&out.image, w / 4, cy).iter().all(|&c| c < 1e-3),
            "{name}"
        );
    }
}

/// The trainer's fast CPU backward (which skips Gaussians by their culled
/// records) is the reference on equirectangular data too: the polar cap,
/// near and far culls leave all-zero records exactly where the reference
/// culls.
#[test]
fn erp_fast_cpu_backward_is_the_reference() {
    let cam = case_erp_camera();
    let g = case_gaussians("extremes", 801, 17, &cam).unwrap();
    let grads = grads_of(9, g.len());
    let splats = project_reference(&g, &cam, 3);
    let culled = splats.iter().filter(|s| **s == Splat2d::default()).count();
    assert!(culled >= 300 && culled < g.len(), "{culled} culled");
    assert_eq!(
        omnisplat::kernels::splat_project_cpu::project_backward_cpu(&g, &cam, 3, &splats, &grads),
        project_backward_reference(&g, &cam, 3, &grads)
    );
}

//! The 3DGS loss (L1 + D-SSIM) and its gradient, the image metrics, Adam
//! and the learning-rate schedule: finite differences, closed forms, an
//! independent numpy SSIM, and the device against the CPU reference.

mod common;

use omnisplat::gpu::Compute;
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::splat_adam::{self, AdamConfig};
use omnisplat::kernels::splat_loss::{self, cases::gradient_error, LossBuffers, LAMBDA_DSSIM};
use omnisplat::splat::metrics;
use omnisplat::splat::optim::{sh_degree_at, LearningRates};
use omnisplat::splat::Gaussians;
use omnisplat::Error;

fn unit(w: u32) -> f32 {
    (w >> 8) as f32 / (1u32 << 24) as f32
}

/// A target in [0.1, 0.9] and a render near it, `w x h` interleaved RGB.
fn pair(w: u32, h: u32, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let n = 3 * w as u64 * h as u64;
    let a = random_words(n, seed);
    let b = random_words(n, seed ^ 0xABCD);
    let target: Vec<f32> = a.iter().map(|&x| 0.1 + 0.8 * unit(x)).collect();
    let render = target
        .iter()
        .zip(&b)
        .map(|(&t, &x)| (t + 0.3 * (unit(x) - 0.5)).clamp(0.0, 1.0))
        .collect();
    (render, target)
}

fn normalised_window() -> [f64; 6] {
    // Written out independently of the crate: exp(-k²/4.5) over its sum.
    let raw: Vec<f64> = (-5i32..=5).map(|k| (-(k * k) as f64 / 4.5).exp()).collect();
    let total: f64 = raw.iter().sum();
    std::array::from_fn(|k| raw[k + 5] / total)
}

// ---------- loss: closed forms and finite differences ----------

#[test]
fn window_is_the_normalised_gaussian_of_sigma_1_5() {
    let g = splat_loss::ssim_weights();
    let want = normalised_window();
    let total: f64 = g[0] + 2.0 * g[1..].iter().sum::<f64>();
    assert!((total - 1.0).abs() < 1e-15, "weights sum to {total}");
    for k in 0..6 {
        assert!(
            (g[k] - want[k]).abs() < 1e-16,
            "tap {k}: {} vs {}",
            g[k],
            want[k]
        );
    }
    // exp(-1/4.5) between neighbours at the centre, exp(-9/4.5) at 4 -> 5.
    assert!((g[1] / g[0] - (-1.0f64 / 4.5).exp()).abs() < 1e-15);
    assert!((g[5] / g[4] - (-9.0f64 / 4.5).exp()).abs() < 1e-15);
}

#[test]
fn loss_gradient_matches_central_differences() {
    let (w, h) = (13u32, 11u32);
    let (render, target) = pair(w, h, 7);
    let n = render.len();
    let picks = random_words(24, 99);
    for lambda in [LAMBDA_DSSIM, 1.0, 0.0] {
        let out = splat_loss::loss_reference(&render, &target, w, h, lambda);
        let scale = out
            .v_render
            .iter()
            .fold(0.0f64, |m, &g| m.max(g.abs() as f64));
        let mut checked = 0;
        // Random elements, and the four corners (the window's zero padding).
        let corners = [
            0,
            3 * (w as usize - 1),
            3 * (w * (h - 1)) as usize + 1,
            n - 1,
        ];
        for e in picks.iter().map(|&p| p as usize % n).chain(corners) {
            let step = 1e-3f32;
            // The L1 kink: stay on one side of it.
            if lambda < 1.0 && (render[e] - target[e]).abs() <= 2.0 * step {
                continue;
            }
            let mut plus = render.clone();
            let mut minus = render.clone();
            plus[e] += step;
            minus[e] -= step;
            let span = plus[e] as f64 - minus[e] as f64;
            let lp = splat_loss::loss_reference(&plus, &target, w, h, lambda).loss;
            let lm = splat_loss::loss_reference(&minus, &target, w, h, lambda).loss;
            let fd = (lp - lm) / span;
            let g = out.v_render[e] as f64;
            assert!(
                (fd - g).abs() <= 1e-4 * scale,
                "lambda {lambda}, element {e}: dL/dr {g:e} vs central difference {fd:e} (largest |dL/dr| {scale:e})"
            );
            checked += 1;
        }
        assert!(
            checked >= 20,
            "only {checked} elements away from the L1 kink"
        );
    }
}

#[test]
fn identical_images_have_ssim_one_and_zero_loss() {
    let (w, h) = (19u32, 14u32);
    let (image, _) = pair(w, h, 3);
    for compute in common::all_devices("identical images") {
        let out = splat_loss::loss(&compute, &image, &image, w, h, LAMBDA_DSSIM).unwrap();
        let tol = if compute.gpu().is_some() { 1e-6 } else { 1e-12 };
        assert!(
            (out.ssim - 1.0).abs() <= tol,
            "{}: ssim {}",
            compute.device_name(),
            out.ssim
        );
        assert!(
            out.loss.abs() <= tol,
            "{}: loss {}",
            compute.device_name(),
            out.loss
        );
        assert_eq!(out.l1, 0.0);
        // A minimum: the gradient vanishes (up to f32 rounding on the device).
        let n = image.len() as f64;
        let worst = out.v_render.iter().fold(0.0f32, |m, &g| m.max(g.abs()));
        assert!(
            worst as f64 <= tol / n,
            "{}: |dL/dr| up to {worst:e}",
            compute.device_name()
        );
    }
    assert!((metrics::ssim(&image, &image, w, h) - 1.0).abs() < 1e-12);
}

/// Σ_k g_k over the taps of a 1D window centred at `x` that stay inside `0..len`.
fn inside(x: i64, len: i64, g: &[f64; 6]) -> f64 {
    (-5i64..=5)
        .filter(|k| (0..len).contains(&(x + k)))
        .map(|k| g[k.unsigned_abs() as usize])
        .sum()
}

#[test]
fn constant_shift_matches_the_hand_computation() {
    // r = a everywhere, t = a + c: with zero padding every blurred map is
    // the value times the window mass inside the image, W(p) = Wx(x) Wy(y),
    // so mu_r = a W, E[r²] = a² W, sigma_r² = a² (W - W²), and so on.
    let g = normalised_window();
    let (c1, c2) = (1e-4f64, 9e-4f64);
    for (w, h, a, c) in [
        (1u32, 1u32, 0.5f32, 0.25f32),
        (4, 3, 0.3, 0.2),
        (17, 12, 0.6, -0.1),
    ] {
        let n = 3 * (w * h) as usize;
        let render = vec![a; n];
        let target = vec![a + c; n];
        let (a, t) = (a as f64, (a + c) as f64);
        let mut sum = 0.0;
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let mass = inside(x, w as i64, &g) * inside(y, h as i64, &g);
                let spread = mass - mass * mass;
                let s = (2.0 * a * t * mass * mass + c1) * (2.0 * a * t * spread + c2)
                    / (((a * a + t * t) * mass * mass + c1) * ((a * a + t * t) * spread + c2));
                sum += s;
            }
        }
        let want = sum / (w * h) as f64;
        let got = metrics::ssim(&render, &target, w, h);
        assert!(
            (got - want).abs() < 1e-12,
            "{w}x{h}: ssim {got} vs hand {want}"
        );
        for compute in common::all_devices("constant shift") {
            let out = splat_loss::loss(&compute, &render, &target, w, h, LAMBDA_DSSIM).unwrap();
            // f32 variances of a flat image are E[x²] - μ² of nearly equal
            // numbers: about 1e-8 off, against C2 = 9e-4.
            let tol = if compute.gpu().is_some() { 1e-4 } else { 1e-12 };
            let lambda = LAMBDA_DSSIM as f64;
            let want_loss = (1.0 - lambda) * (t - a).abs() + lambda * (1.0 - want);
            assert!(
                (out.ssim - want).abs() < tol,
                "{w}x{h} {}: {} vs {want}",
                compute.device_name(),
                out.ssim
            );
            assert!(
                (out.loss - want_loss).abs() < tol,
                "{w}x{h}: loss {} vs {want_loss}",
                out.loss
            );
        }
    }
}

#[test]
fn ssim_matches_a_direct_two_dimensional_window() {
    // The 11 x 11 window applied directly (not separably), zero outside.
    let (w, h) = (9usize, 7usize);
    let (render, target) = pair(w as u32, h as u32, 11);
    let g = normalised_window();
    let blur = |f: &dyn Fn(usize) -> f64, x: usize, y: usize| -> f64 {
        let mut acc = 0.0;
        for dy in -5i64..=5 {
            for dx in -5i64..=5 {
                let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                if (0..w as i64).contains(&xx) && (0..h as i64).contains(&yy) {
                    acc += g[dx.unsigned_abs() as usize]
                        * g[dy.unsigned_abs() as usize]
                        * f(yy as usize * w + xx as usize);
                }
            }
        }
        acc
    };
    let mut sum = 0.0;
    for c in 0..3 {
        let r = |p: usize| render[3 * p + c] as f64;
        let t = |p: usize| target[3 * p + c] as f64;
        for y in 0..h {
            for x in 0..w {
                let mr = blur(&r, x, y);
                let mt = blur(&t, x, y);
                let vr = blur(&|p| r(p) * r(p), x, y) - mr * mr;
                let vt = blur(&|p| t(p) * t(p), x, y) - mt * mt;
                let cov = blur(&|p| r(p) * t(p), x, y) - mr * mt;
                sum += (2.0 * mr * mt + 1e-4) * (2.0 * cov + 9e-4)
                    / ((mr * mr + mt * mt + 1e-4) * (vr + vt + 9e-4));
            }
        }
    }
    let want = sum / (3 * w * h) as f64;
    let got = metrics::ssim(&render, &target, w as u32, h as u32);
    assert!((got - want).abs() < 1e-13, "ssim {got} vs direct {want}");
    assert!(want < 0.99, "the pair is not trivially similar: {want}");
}

/// The 3DGS `ssim()` and `l1_loss` in numpy (float64, zero-padded 2D window
/// correlation as `F.conv2d(padding=5)`), on images passed as f32 files.
const NUMPY_SSIM: &str = r#"
import sys
import numpy as np
w, h = int(sys.argv[3]), int(sys.argv[4])
r = np.fromfile(sys.argv[1], dtype="<f4").astype(np.float64).reshape(h, w, 3)
t = np.fromfile(sys.argv[2], dtype="<f4").astype(np.float64).reshape(h, w, 3)
k = np.arange(11) - 5
g = np.exp(-k ** 2 / (2 * 1.5 ** 2))
g /= g.sum()
win = np.outer(g, g)
def conv(x):
    p = np.pad(x, 5)
    out = np.zeros_like(x)
    for dy in range(11):
        for dx in range(11):
            out += win[dy, dx] * p[dy:dy + h, dx:dx + w]
    return out
maps = []
for c in range(3):
    a, b = r[:, :, c], t[:, :, c]
    m1, m2 = conv(a), conv(b)
    s1 = conv(a * a) - m1 ** 2
    s2 = conv(b * b) - m2 ** 2
    s12 = conv(a * b) - m1 * m2
    C1, C2 = 0.01 ** 2, 0.03 ** 2
    maps.append(((2 * m1 * m2 + C1) * (2 * s12 + C2)) / ((m1 ** 2 + m2 ** 2 + C1) * (s1 + s2 + C2)))
print(repr(float(np.mean(maps))), repr(float(np.abs(r - t).mean())))
"#;

#[test]
fn matches_an_independent_numpy_implementation() {
    use std::process::Command;
    let numpy = Command::new("python3")
        .args(["-c", "import numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !numpy {
        eprintln!("SKIPPED: numpy SSIM comparison: python3 with numpy is not available");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for (w, h, seed) in [(23u32, 17u32, 5u64), (6, 30, 8)] {
        let (render, target) = pair(w, h, seed);
        let (rp, tp) = (dir.path().join("r.f32"), dir.path().join("t.f32"));
        std::fs::write(&rp, bytemuck::cast_slice::<f32, u8>(&render)).unwrap();
        std::fs::write(&tp, bytemuck::cast_slice::<f32, u8>(&target)).unwrap();
        let out = Command::new("python3")
            .args(["-c", NUMPY_SSIM])
            .arg(&rp)
            .arg(&tp)
            .args([w.to_string(), h.to_string()])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        let v: Vec<f64> = text
            .split_whitespace()
            .map(|x| x.parse().unwrap())
            .collect();
        let (ssim, l1) = (v[0], v[1]);
        let ours = splat_loss::loss_reference(&render, &target, w, h, LAMBDA_DSSIM);
        assert!(
            (ours.ssim - ssim).abs() < 1e-12,
            "{w}x{h}: ssim {} vs numpy {ssim}",
            ours.ssim
        );
        assert!(
            (ours.l1 - l1).abs() < 1e-12,
            "{w}x{h}: l1 {} vs numpy {l1}",
            ours.l1
        );
        let lambda = LAMBDA_DSSIM as f64;
        let loss = (1.0 - lambda) * l1 + lambda * (1.0 - ssim);
        assert!((ours.loss - loss).abs() < 1e-12);
        eprintln!("{w}x{h}: numpy ssim {ssim:.12}, ours {:.12}", ours.ssim);
    }
}

// ---------- loss: device ----------

#[test]
fn device_loss_matches_the_reference_and_buffers_are_reusable() {
    let Some(Compute::Gpu(ctx)) = common::gpu_or_skip("device loss") else {
        return;
    };
    let (w, h) = (41u32, 29u32);
    let n = 3 * (w * h) as u64;
    let bufs = LossBuffers::new(&ctx, w, h).unwrap();
    let v = ctx.storage_buffer("v_render", n * 4).unwrap();
    // Two different pairs through the same buffers: nothing of the first
    // may leak into the second.
    for seed in [1u64, 2] {
        let (render, target) = pair(w, h, seed);
        let r = ctx
            .upload_bytes("r", bytemuck::cast_slice(&render))
            .unwrap();
        let t = ctx
            .upload_bytes("t", bytemuck::cast_slice(&target))
            .unwrap();
        let mut batch = ctx.batch("loss twice");
        splat_loss::record(&mut batch, &bufs, &r, &t, w, h, LAMBDA_DSSIM, &v).unwrap();
        let slot = bufs.read_totals(&mut batch);
        let grad = batch.read(&v, 0, n * 4);
        let back = batch.finish().unwrap();
        let totals = LossBuffers::decode_totals(&back, slot);
        let want = splat_loss::loss_reference(&render, &target, w, h, LAMBDA_DSSIM);
        assert!(
            (totals.loss - want.loss).abs() < 1e-5 * want.loss,
            "{totals:?} vs {}",
            want.loss
        );
        assert!(
            (totals.ssim - want.ssim).abs() < 1e-5,
            "{totals:?} vs {}",
            want.ssim
        );
        assert!((totals.l1 - want.l1).abs() < 1e-5 * want.l1);
        assert!(
            (totals.mse - want.mse).abs() < 1e-5 * want.mse,
            "{totals:?} vs {}",
            want.mse
        );
        let direct: f64 = render
            .iter()
            .zip(&target)
            .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
            .sum::<f64>()
            / n as f64;
        assert!((want.mse - direct).abs() <= 1e-12 * direct);
        let (err, at) = gradient_error(&back.floats(grad), &want.v_render, 1.0 / n as f64);
        assert!(
            err < 2e-4,
            "seed {seed}: gradient element {at} off by {err:e} of the largest"
        );
    }
    // Buffers for another size are refused, not misread.
    let other = LossBuffers::new(&ctx, w + 1, h).unwrap();
    let r = ctx.storage_buffer("r", n * 4).unwrap();
    let mut batch = ctx.batch("wrong size");
    let e = splat_loss::record(&mut batch, &other, &r, &r, w, h, 0.2, &v);
    assert!(matches!(e, Err(Error::InvalidArgument(_))), "{e:?}");
}

#[test]
fn bad_loss_input_is_refused() {
    let (w, h) = (5u32, 4u32);
    let (render, target) = pair(w, h, 1);
    let mut nan = render.clone();
    nan[7] = f32::NAN;
    let mut huge = render.clone();
    huge[3] = 1e9;
    for compute in common::all_devices("bad loss input") {
        let refused = |r: &[f32], t: &[f32], w: u32, h: u32, lambda: f32| {
            matches!(
                splat_loss::loss(&compute, r, t, w, h, lambda),
                Err(Error::InvalidArgument(_))
            )
        };
        assert!(refused(&nan, &target, w, h, 0.2), "NaN pixel");
        assert!(refused(&huge, &target, w, h, 0.2), "pixel past MAX_ABS");
        assert!(refused(&render[1..], &target, w, h, 0.2), "short render");
        assert!(
            refused(&render, &target, w + 1, h, 0.2),
            "size does not match"
        );
        assert!(refused(&[], &[], 0, 3, 0.2), "zero width");
        assert!(refused(&render, &target, w, h, 1.5), "lambda past 1");
        assert!(refused(&render, &target, w, h, f32::NAN), "NaN lambda");
        assert!(splat_loss::loss(&compute, &render, &target, w, h, 0.2).is_ok());
    }
    assert!(metrics::psnr(&render, &target[1..]).is_nan());
    assert!(metrics::ssim(&render, &target, w, h + 1).is_nan());
    assert!(metrics::ssim(&nan, &target, w, h).is_nan());
}

// ---------- metrics ----------

#[test]
fn psnr_of_known_errors() {
    let target = vec![0.5f32; 300];
    // A uniform error d has MSE d², PSNR -20 log10 d: 0.1 -> 20 dB.
    for (d, db) in [(0.1f32, 20.0f64), (0.01, 40.0), (0.5, 6.020599913279624)] {
        let render: Vec<f32> = target.iter().map(|&t| t + d).collect();
        let got = metrics::psnr(&render, &target);
        let exact = -20.0 * ((0.5f32 + d) as f64 - 0.5).log10();
        assert!((got - exact).abs() < 1e-9, "d = {d}: {got} dB vs {exact}");
        assert!((got - db).abs() < 1e-4, "d = {d}: {got} dB vs {db}");
    }
    // Half the channels off by 0.2: MSE 0.02, 16.99 dB.
    let render: Vec<f32> = (0..300)
        .map(|i| if i % 2 == 0 { 0.7 } else { 0.5 })
        .collect();
    let mse = (0.7f32 as f64 - 0.5).powi(2) / 2.0;
    assert!((metrics::psnr(&render, &target) - 10.0 * (1.0 / mse).log10()).abs() < 1e-9);
    assert_eq!(metrics::psnr(&target, &target), f64::INFINITY);
    assert!(metrics::psnr(&[], &[]).is_nan());
}

// ---------- Adam ----------

fn gaussians(n: usize, seed: u64, scale: f32) -> Gaussians {
    let w = random_words(59 * n as u64, seed);
    let mut it = w.iter().map(|&x| (unit(x) - 0.5) * 2.0 * scale);
    let mut take = || it.next().unwrap();
    Gaussians {
        means: (0..n).map(|_| [take(), take(), take()]).collect(),
        log_scales: (0..n).map(|_| [take(), take(), take()]).collect(),
        quats: (0..n).map(|_| [take(), take(), take(), take()]).collect(),
        opacity_logits: (0..n).map(|_| take()).collect(),
        sh_dc: (0..n).map(|_| [take(), take(), take()]).collect(),
        sh_rest: (0..n * 45).map(|_| take()).collect(),
    }
}

fn flat(g: &Gaussians) -> Vec<f32> {
    let mut v: Vec<f32> = g.means.iter().flatten().copied().collect();
    v.extend(g.log_scales.iter().flatten());
    v.extend(g.quats.iter().flatten());
    v.extend(&g.opacity_logits);
    v.extend(g.sh_dc.iter().flatten());
    v.extend(&g.sh_rest);
    v
}

/// The float ranges of `flat`'s groups, for per-group learning rates.
fn group_of(i: usize, n: usize) -> usize {
    let mut end = 0;
    for (k, f) in omnisplat::splat::device::GROUP_FLOATS.iter().enumerate() {
        end += f * n;
        if i < end {
            return k;
        }
    }
    unreachable!()
}

#[test]
fn adam_matches_a_hand_unrolled_two_step_update() {
    let (lr, p0) = (0.01f64, [0.5f64, -1.0, 2.0, 0.0]);
    let (g1, g2) = ([0.2f64, -3.0, 1e-3, 0.0], [-0.1f64, -1.0, 5e-3, 2.0]);
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-15f64);
    let mut want = [0.0; 4];
    for i in 0..4 {
        let m1 = (1.0 - b1) * g1[i];
        let v1 = (1.0 - b2) * g1[i] * g1[i];
        let p1 = p0[i] - lr * (m1 / (1.0 - b1)) / ((v1 / (1.0 - b2)).sqrt() + eps);
        let m2 = b1 * m1 + (1.0 - b1) * g2[i];
        let v2 = b2 * v1 + (1.0 - b2) * g2[i] * g2[i];
        let mh = m2 / (1.0 - b1 * b1);
        let vh = v2 / (1.0 - b2 * b2);
        want[i] = p1 - lr * mh / (vh.sqrt() + eps);
    }
    let cfg = AdamConfig::default();
    let mut p: Vec<f32> = p0.iter().map(|&x| x as f32).collect();
    let (mut m, mut v) = (vec![0.0f32; 4], vec![0.0f32; 4]);
    let g1f: Vec<f32> = g1.iter().map(|&x| x as f32).collect();
    let g2f: Vec<f32> = g2.iter().map(|&x| x as f32).collect();
    splat_adam::adam_reference(&mut p, &g1f, &mut m, &mut v, lr as f32, 1, &cfg);
    splat_adam::adam_reference(&mut p, &g2f, &mut m, &mut v, lr as f32, 2, &cfg);
    for i in 0..4 {
        assert!(
            (p[i] as f64 - want[i]).abs() < 1e-6 * want[i].abs().max(1.0),
            "parameter {i}: {} vs hand {}",
            p[i],
            want[i]
        );
    }
    // Parameter 3 saw g = 0 then 2: one full step of about lr.
    assert!((p[3] as f64 - want[3]).abs() < 1e-7 && want[3] < -0.005);
}

#[test]
fn first_step_moves_each_parameter_by_lr_sign() {
    // From zero moments, bias correction makes the first step
    // lr g / (|g| + eps) = lr sign(g) whatever |g| is.
    let n = 37;
    let params = gaussians(n, 4, 1.0);
    let mut grads = gaussians(n, 5, 1.0);
    grads.sh_rest[0] = 0.0;
    grads.means[1][2] = 1e30; // clamped, still one lr
    grads.quats[2][1] = -1e-9;
    let lrs = LearningRates::original(2.0).at(1);
    for compute in common::all_devices("adam first step") {
        let mut p = params.clone();
        let (mut m, mut v) = (params.zeros_like(), params.zeros_like());
        splat_adam::step_gaussians(
            &compute,
            &mut p,
            &grads,
            &mut m,
            &mut v,
            lrs,
            1,
            &AdamConfig::default(),
        )
        .unwrap();
        let (before, after, g) = (flat(&params), flat(&p), flat(&grads));
        for i in 0..before.len() {
            let lr = lrs[group_of(i, n)] as f64;
            let moved = after[i] as f64 - before[i] as f64;
            let want = if g[i] == 0.0 {
                0.0
            } else {
                -lr * (g[i] as f64).signum()
            };
            // f32 parameters near 1 resolve a step to about 1e-7.
            assert!(
                (moved - want).abs() <= 1e-3 * lr + 2e-7,
                "{} float {i}: moved {moved:e}, lr sign(g) = {want:e} (g = {})",
                compute.device_name(),
                g[i]
            );
        }
        assert!(flat(&v).iter().all(|x| x.is_finite()));
    }
}

#[test]
fn non_finite_gradients_are_skipped_and_counted_per_group() {
    // NaN / ±inf in three groups: those floats keep parameter and moments,
    // every other float takes its step, and the counts name the groups.
    let n = 29;
    let params = gaussians(n, 11, 1.0);
    let mut grads = gaussians(n, 12, 1.0);
    grads.means[3][1] = f32::NAN;
    grads.means[20][0] = f32::INFINITY;
    grads.opacity_logits[7] = f32::NEG_INFINITY;
    grads.sh_rest[100] = f32::NAN;
    let lrs = LearningRates::original(1.0).at(1);
    let cfg = AdamConfig::default();
    for compute in common::all_devices("adam non-finite gradients") {
        let mut p = params.clone();
        let (mut m, mut v) = (params.zeros_like(), params.zeros_like());
        let skipped =
            splat_adam::step_gaussians(&compute, &mut p, &grads, &mut m, &mut v, lrs, 1, &cfg)
                .unwrap();
        assert_eq!(
            skipped,
            [2, 0, 0, 1, 0, 1],
            "{}: per-group counts",
            compute.device_name()
        );
        let (before, after, g) = (flat(&params), flat(&p), flat(&grads));
        let moments = flat(&v);
        for i in 0..before.len() {
            if g[i].is_finite() {
                assert!(
                    after[i] != before[i] || g[i] == 0.0,
                    "{}: float {i} with gradient {} did not move",
                    compute.device_name(),
                    g[i]
                );
            } else {
                assert_eq!(after[i], before[i], "float {i} ({}) moved", g[i]);
                assert_eq!(moments[i], 0.0, "float {i}'s v changed");
            }
            assert!(after[i].is_finite(), "float {i} became {}", after[i]);
        }
    }
}

#[test]
fn device_adam_matches_the_reference_over_several_steps() {
    let Some(gpu) = common::gpu_or_skip("device adam") else {
        return;
    };
    let n = 301;
    let start = gaussians(n, 8, 0.05);
    let schedule = LearningRates::original(3.0);
    let cfg = AdamConfig::default();
    let mut on = [start.clone(), start.clone()];
    let mut moments = [
        [start.zeros_like(), start.zeros_like()],
        [start.zeros_like(), start.zeros_like()],
    ];
    for step in 1..=4u32 {
        let grads = gaussians(n, 100 + step as u64, 1e-2);
        for (k, compute) in [Compute::Cpu, gpu.clone()].iter().enumerate() {
            let [m, v] = &mut moments[k];
            splat_adam::step_gaussians(
                compute,
                &mut on[k],
                &grads,
                m,
                v,
                schedule.at(step),
                step,
                &cfg,
            )
            .unwrap();
        }
    }
    for (what, a, b) in [
        ("params", flat(&on[0]), flat(&on[1])),
        ("m", flat(&moments[0][0]), flat(&moments[1][0])),
        ("v", flat(&moments[0][1]), flat(&moments[1][1])),
    ] {
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                splat_adam::cases::close(*y, *x),
                "{what} float {i}: gpu {y} vs reference {x}"
            );
        }
    }
    assert_ne!(flat(&on[0]), flat(&start), "the steps moved something");
}

#[test]
fn bad_adam_input_is_refused() {
    let p = gaussians(3, 1, 1.0);
    let lrs = LearningRates::original(1.0).at(0);
    let cfg = AdamConfig::default();
    for compute in common::all_devices("bad adam input") {
        let run = |grads: &Gaussians, m: &Gaussians, lrs: [f32; 6], step: u32, cfg: &AdamConfig| {
            let (mut p, mut m, mut v) = (p.clone(), m.clone(), p.zeros_like());
            splat_adam::step_gaussians(&compute, &mut p, grads, &mut m, &mut v, lrs, step, cfg)
        };
        let zeros = p.zeros_like();
        let refused = |r: omnisplat::Result<[u64; 6]>| matches!(r, Err(Error::InvalidArgument(_)));
        assert!(refused(run(&p, &zeros, lrs, 0, &cfg)), "step 0");
        let mut nan = p.clone();
        nan.sh_rest[17] = f32::NAN;
        assert!(refused(run(&p, &nan, lrs, 1, &cfg)), "NaN moment");
        let mut short = p.clone();
        short.quats.pop();
        assert!(
            refused(run(&short, &zeros, lrs, 1, &cfg)),
            "short gradient group"
        );
        assert!(
            refused(run(&p, &gaussians(2, 1, 1.0), lrs, 1, &cfg)),
            "m of another size"
        );
        let mut negative = lrs;
        negative[3] = -1.0;
        assert!(
            refused(run(&p, &zeros, negative, 1, &cfg)),
            "negative learning rate"
        );
        let bad = AdamConfig { beta2: 1.0, ..cfg };
        assert!(refused(run(&p, &zeros, lrs, 1, &bad)), "beta2 = 1");
        assert!(run(&p, &zeros, lrs, 1, &cfg).is_ok());
    }
}

// ---------- schedule ----------

#[test]
fn learning_rates_follow_the_original_schedule() {
    let scale = 4.5f32;
    let lr = LearningRates::original(scale);
    let close = |a: f32, b: f64| ((a as f64 - b) / b).abs() < 1e-6;
    let first = lr.at(0);
    assert!(close(first[0], 1.6e-4 * scale as f64), "{}", first[0]);
    assert!(close(lr.at(30_000)[0], 1.6e-6 * scale as f64));
    assert!(
        close(lr.at(90_000)[0], 1.6e-6 * scale as f64),
        "clamped past max_steps"
    );
    // Log-linear: the midpoint is the geometric mean, a quarter in is
    // init^(3/4) final^(1/4), and each step multiplies by the same factor.
    let (a, b) = (1.6e-4 * scale as f64, 1.6e-6 * scale as f64);
    assert!(close(lr.at(15_000)[0], (a * b).sqrt()));
    assert!(close(lr.at(7_500)[0], a.powf(0.75) * b.powf(0.25)));
    let ratio = lr.at(1001)[0] as f64 / lr.at(1000)[0] as f64;
    assert!(
        (ratio - (b / a).powf(1.0 / 30_000.0)).abs() < 1e-6,
        "{ratio}"
    );
    // The other groups are constant, at the original's values.
    for step in [0, 1, 12_345, 30_000] {
        let r = lr.at(step);
        assert_eq!(&r[1..], &[0.005, 0.001, 0.025, 0.0025, 0.0025 / 20.0]);
    }
}

#[test]
fn sh_degree_rises_every_thousand_iterations() {
    let got: Vec<u32> = [1, 999, 1000, 1999, 2000, 2999, 3000, 4000, 30_000]
        .iter()
        .map(|&i| sh_degree_at(i, 3))
        .collect();
    assert_eq!(got, [0, 0, 1, 1, 2, 2, 3, 3, 3]);
    assert_eq!(sh_degree_at(5000, 1), 1);
    assert_eq!(sh_degree_at(5000, 0), 0);
}

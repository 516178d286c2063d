//! 3DGS projection, backward: the loss gradient with respect to each
//! Gaussian's parameters ([`Gaussians`] layout) from the gradient with
//! respect to its [`Splat2d`] record ([`Splat2dGrad`]: mean, conic, colour,
//! opacity). Host wrapper of `shaders/splat_project_bwd.wgsl` and its f64
//! CPU reference side by side; the reference is the exact derivative of
//! [`super::splat_project_fwd::project_reference`], which the tests check
//! by central finite differences.
//!
//! The chain, per visible Gaussian (culled ones get zeros):
//! - conic `C = Σ2d⁻¹`: `dL/dΣ2d = -C G C` (G the conic gradient as a
//!   symmetric matrix, its off-diagonal halved);
//! - `Σ2d = K Kᵀ + blur`, `K = J W M`: `dL/dK = 2 (dL/dΣ2d) K`, then
//!   `dL/dM = (J W)ᵀ dL/dK` and `dL/dJ = dL/dK Mᵀ Wᵀ`;
//! - `M = R diag(s)`: log scales through `exp`, the rotation through the
//!   quaternion formula and then its normalisation (so the gradient of
//!   `q` is orthogonal to `q`);
//! - `J` at the clamped `x = z · clamp(x/z)`: in a clamped axis `x` gets
//!   nothing and `z` gets the term of the clamped position (the exact
//!   derivative; the original 3DGS zeroes the `x` term the same way); the
//!   equirectangular camera's `J` is unclamped, its exact derivative
//!   ([`CameraF64::erp_backward`]);
//! - the mean's projection, and the SH view direction `normalize(p - c)`;
//! - colour `max(sh + 0.5, 0)`: no gradient in a clamped channel; SH
//!   coefficients above the active degree get exactly zero;
//! - opacity through the sigmoid.
//!
//! The extent is not differentiated (it only bins tiles).

use rayon::prelude::*;

use super::splat_project_fwd::{
    check_device_gaussians, project_one, sh_coefficient, validate, validate_camera, CameraF64,
};
use super::wgsl::splat_project_bwd::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer};
use crate::splat::device::{DeviceGaussians, GROUP_NAMES};
use crate::splat::math::{
    dot3, mat_vec, normalize_quat_backward, quat_to_rotation_backward, sh_basis_gradient, sigmoid,
    transpose, Mat3,
};
use crate::splat::types::{sh_coeffs, Camera, Gaussians, Splat2dGrad, MAX_SH_DEGREE, SH_REST};

pub const SHADER: &str = super::wgsl::splat_project_bwd::NAME;
/// Invocations per workgroup (one Gaussian each).
pub const WG: u64 = 32;
/// Storage bindings of the kernel: six parameter groups, the record
/// gradients, six gradient groups.
pub const STORAGE_BINDINGS: u32 = 13;

/// The gradients of one Gaussian, f64.
#[derive(Debug, Clone, Copy)]
pub struct GaussianGrad {
    pub mean: [f64; 3],
    pub log_scale: [f64; 3],
    pub quat: [f64; 4],
    pub opacity_logit: f64,
    /// Coefficient `k` (0 = DC) of each channel.
    pub sh: [[f64; 3]; 16],
}

/// The backward pass of Gaussian `i` in f64 (`None` when it is culled).
pub fn backward_one(
    g: &Gaussians,
    i: usize,
    cam: &CameraF64,
    sh_degree: u32,
    grad: &Splat2dGrad,
) -> Option<GaussianGrad> {
    let f = project_one(g, i, cam, sh_degree)?;
    let d_mean2d = grad.mean.map(|x| x as f64);
    let d_conic = grad.conic.map(|x| x as f64);
    let d_colour = grad.colour.map(|x| x as f64);

    // Colour and SH.
    let mut sh = [[0.0; 3]; 16];
    let mut d_dir = [0.0; 3];
    let basis_grad = sh_basis_gradient(sh_degree, f.dir);
    let d_sh: [f64; 3] = std::array::from_fn(|c| {
        if f.sh_shifted[c] >= 0.0 {
            d_colour[c]
        } else {
            0.0
        }
    });
    for (k, shk) in sh.iter_mut().enumerate().take(sh_coeffs(sh_degree)) {
        let coeff = sh_coefficient(g, i, k);
        for c in 0..3 {
            shk[c] = f.basis[k] * d_sh[c];
        }
        let along = dot3(coeff, d_sh);
        for a in 0..3 {
            d_dir[a] += along * basis_grad[k][a];
        }
    }
    // Through dir = v / |v|.
    let radial = dot3(f.dir, d_dir);
    let mut d_p: [f64; 3] = std::array::from_fn(|a| (d_dir[a] - radial * f.dir[a]) / f.dir_len);

    // Opacity through the sigmoid.
    // σ'(x) = σ(x) σ(-x), not σ (1 - σ), which cancels for an opaque splat.
    let logit = g.opacity_logits[i] as f64;
    let opacity_logit = grad.opacity as f64 * f.opacity * sigmoid(-logit);

    // Conic -> Σ2d: H = -C G C, G with the off-diagonal halved.
    let c = [[f.conic[0], f.conic[1]], [f.conic[1], f.conic[2]]];
    let gm = [
        [d_conic[0], 0.5 * d_conic[1]],
        [0.5 * d_conic[1], d_conic[2]],
    ];
    let mul2 = |a: [[f64; 2]; 2], b: [[f64; 2]; 2]| -> [[f64; 2]; 2] {
        std::array::from_fn(|r| std::array::from_fn(|s| a[r][0] * b[0][s] + a[r][1] * b[1][s]))
    };
    let cgc = mul2(mul2(c, gm), c);
    let h = cgc.map(|row| row.map(|x| -x));
    // Σ2d = K Kᵀ + blur: dL/dK = 2 H K (rows of K are f.k).
    let d_k: [[f64; 3]; 2] = std::array::from_fn(|r| {
        std::array::from_fn(|j| 2.0 * (h[r][0] * f.k[0][j] + h[r][1] * f.k[1][j]))
    });
    // K = T M: dL/dM = Tᵀ dL/dK (3x3), dL/dT = dL/dK Mᵀ (rows).
    let mut d_m: Mat3 = [[0.0; 3]; 3];
    for (a, row) in d_m.iter_mut().enumerate() {
        for (b, x) in row.iter_mut().enumerate() {
            *x = f.tmat[0][a] * d_k[0][b] + f.tmat[1][a] * d_k[1][b];
        }
    }
    let d_t = [mat_vec(&f.m, d_k[0]), mat_vec(&f.m, d_k[1])];
    // T = J W: dL/dJ = dL/dT Wᵀ (row r: W dL/dT_r).
    let d_j = [
        mat_vec(&cam.rotation, d_t[0]),
        mat_vec(&cam.rotation, d_t[1]),
    ];

    // M = R diag(s).
    let mut d_rot: Mat3 = [[0.0; 3]; 3];
    let mut log_scale = [0.0; 3];
    for a in 0..3 {
        for b in 0..3 {
            d_rot[a][b] = d_m[a][b] * f.scale[b];
            log_scale[b] += d_m[a][b] * f.rot[a][b];
        }
    }
    for (b, ls) in log_scale.iter_mut().enumerate() {
        *ls *= f.scale[b];
    }
    let d_qn = quat_to_rotation_backward(f.qn, &d_rot);
    let quat = normalize_quat_backward(f.qn, f.qnorm, d_qn);

    // The camera-frame mean: J and the projected mean, through the camera.
    let mut d_tc = cam.backward(f.t, d_mean2d, d_j);
    // The depth (the depth render's), when a depth loss gave it a gradient.
    let through_depth = cam.depth_backward(f.t, grad.depth as f64);
    for a in 0..3 {
        d_tc[a] += through_depth[a];
    }
    let through_t = mat_vec(&transpose(&cam.rotation), d_tc);
    for a in 0..3 {
        d_p[a] += through_t[a];
    }
    Some(GaussianGrad {
        mean: d_p,
        log_scale,
        quat,
        opacity_logit,
        sh,
    })
}

/// Write one Gaussian's gradients into the f32 layout (`None`: zeros).
fn store(out: &mut Gaussians, i: usize, gg: Option<GaussianGrad>) {
    let Some(gg) = gg else { return };
    let f = |v: f64| v as f32;
    out.means[i] = gg.mean.map(f);
    out.log_scales[i] = gg.log_scale.map(f);
    out.quats[i] = gg.quat.map(f);
    out.opacity_logits[i] = f(gg.opacity_logit);
    out.sh_dc[i] = gg.sh[0].map(f);
    for k in 1..16 {
        for c in 0..3 {
            out.sh_rest[i * SH_REST + 3 * (k - 1) + c] = f(gg.sh[k][c]);
        }
    }
}

fn check_grads(g: &Gaussians, grads: &[Splat2dGrad]) -> Result<()> {
    if grads.len() != g.len() {
        return Err(Error::InvalidArgument(format!(
            "{} splat gradients for {} Gaussians",
            grads.len(),
            g.len()
        )));
    }
    let floats: &[f32] = bytemuck::cast_slice(grads);
    if let Some(at) = floats.iter().position(|x| !x.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "splat gradient {} holds {}: gradients must be finite",
            at / super::splat_raster_bwd::SLOT as usize,
            floats[at]
        )));
    }
    Ok(())
}

/// Upload record gradients (tests, and this kernel run on its own).
pub fn upload_grads(ctx: &GpuContext, label: &str, grads: &[Splat2dGrad]) -> Result<TrackedBuffer> {
    let bytes = (std::mem::size_of_val(grads) as u64).max(4);
    ctx.check_binding(label, bytes)?;
    let b = ctx.storage_buffer(label, bytes)?;
    ctx.write_bytes(&b, 0, bytemuck::cast_slice(grads));
    Ok(b)
}

/// CPU reference: the parameter gradients, f64 inside, in parallel over
/// Gaussians. Inputs as [`validate`] accepts them, `grads` one per Gaussian.
pub fn project_backward_reference(
    g: &Gaussians,
    cam: &Camera,
    sh_degree: u32,
    grads: &[Splat2dGrad],
) -> Gaussians {
    let c = CameraF64::new(cam);
    let per: Vec<Option<GaussianGrad>> = (0..g.len())
        .into_par_iter()
        .map(|i| backward_one(g, i, &c, sh_degree, &grads[i]))
        .collect();
    let mut out = g.zeros_like();
    for (i, gg) in per.into_iter().enumerate() {
        store(&mut out, i, gg);
    }
    out
}

/// The parameter gradients, on the device or (CPU) by the reference.
pub fn project_backward(
    compute: &Compute,
    g: &Gaussians,
    cam: &Camera,
    sh_degree: u32,
    grads: &[Splat2dGrad],
) -> Result<Gaussians> {
    validate(g, cam, sh_degree)?;
    check_grads(g, grads)?;
    match compute {
        Compute::Cpu => Ok(project_backward_reference(g, cam, sh_degree, grads)),
        Compute::Gpu(ctx) => {
            if g.is_empty() {
                return Ok(g.zeros_like());
            }
            let d = DeviceGaussians::upload(ctx, "project_backward gaussians", g)?;
            let grad_buf = upload_grads(ctx, "splat grads", grads)?;
            let out = DeviceGaussians::zeros(ctx, "parameter grads", g.len() as u32)?;
            let mut batch = ctx.batch("splat_project_bwd");
            record(&mut batch, &d, cam, sh_degree, &grad_buf, &out)?;
            let read = out.read(&mut batch);
            let back = batch.finish()?;
            Ok(read.decode(&back))
        }
    }
}

/// Record the backward projection into `batch`: `grads` holds one
/// [`Splat2dGrad`] (40 bytes) per Gaussian of `g`; every element of every
/// group of `out` (shaped like `g`) is overwritten, culled Gaussians and
/// coefficients above `sh_degree` with zeros. Nothing is read back.
pub fn record(
    batch: &mut Batch<'_>,
    g: &DeviceGaussians,
    cam: &Camera,
    sh_degree: u32,
    grads: &TrackedBuffer,
    out: &DeviceGaussians,
) -> Result<()> {
    if sh_degree > MAX_SH_DEGREE {
        return Err(Error::InvalidArgument(format!(
            "sh_degree {sh_degree}: at most {MAX_SH_DEGREE}"
        )));
    }
    validate_camera(cam)?;
    check_device_gaussians(g, "splat_project_bwd parameters")?;
    check_device_gaussians(out, "splat_project_bwd gradients")?;
    if out.len != g.len {
        return Err(Error::InvalidArgument(format!(
            "splat_project_bwd: {} gradient slots for {} Gaussians",
            out.len, g.len
        )));
    }
    let need = g.len as u64 * std::mem::size_of::<Splat2dGrad>() as u64;
    if grads.size() < need {
        return Err(Error::InvalidArgument(format!(
            "splat_project_bwd: record gradients of {} bytes, {} Gaussians need {need}",
            grads.size(),
            g.len
        )));
    }
    if g.len == 0 {
        return Ok(());
    }
    let ctx = batch.ctx();
    let have = ctx.limits().max_storage_buffers_per_shader_stage;
    if have < STORAGE_BINDINGS {
        return Err(Error::InvalidArgument(format!(
            "splat_project_bwd binds {STORAGE_BINDINGS} storage buffers ({} in, the record gradients, {} out); this device allows {have} per stage",
            GROUP_NAMES.len(),
            GROUP_NAMES.len()
        )));
    }
    let kernel = ctx.kernel(SHADER, SOURCE, "project_backward")?;
    let grid = fold_workgroups(
        (g.len as u64).div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    let mut bindings: Vec<wgpu::BindingResource<'_>> =
        g.groups().iter().map(|b| b.as_entire_binding()).collect();
    bindings.push(grads.as_entire_binding());
    bindings.extend(out.groups().iter().map(|b| b.as_entire_binding()));
    let p = super::splat_project_fwd::params(cam, sh_degree, g.len);
    let params = Params {
        row0: p.row0,
        row1: p.row1,
        row2: p.row2,
        centre: p.centre,
        fx: p.fx,
        fy: p.fy,
        cx: p.cx,
        cy: p.cy,
        width: p.width,
        height: p.height,
        lim_x: p.lim_x,
        lim_y: p.lim_y,
        count: p.count,
        sh_degree: p.sh_degree,
        model: p.model,
        pad1: 0,
    };
    batch.dispatch(&kernel, &params, &bindings, grid)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_project_bwd.toml`),
/// on the forward kernel's test scene; built only with the `conformance`
/// feature.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;
    use std::sync::Arc;

    use crate::kernels::conformance::{CaseReport, CaseSpec, SENTINEL};
    use crate::kernels::splat_project_fwd::cases::{
        case_camera_named, case_gaussians, sample, Rng,
    };
    use crate::splat::device::GROUP_FLOATS;

    /// Record gradients of the size a rasterizer hands back: each field
    /// uniform in ±1, the conic's scaled by the splat's area (px²), so
    /// every chain term is exercised at its natural size.
    pub fn case_grads(n: u64, seed: u64) -> Vec<Splat2dGrad> {
        (0..n)
            .into_par_iter()
            .map(|i| {
                let mut r = Rng::new(seed ^ 0x6A7D, i);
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

    /// Tolerance: every group's error, as the norm of the difference over
    /// the norm of the reference's group of that Gaussian (plus 1e-30 for
    /// all-zero groups).
    pub const BWD_TOLERANCE: f64 = 1e-3;

    /// The groups of Gaussian i of `g`, as slices, in GROUP_NAMES order.
    fn groups(g: &Gaussians, i: usize) -> [&[f32]; 6] {
        [
            &g.means[i],
            &g.log_scales[i],
            &g.quats[i],
            std::slice::from_ref(&g.opacity_logits[i]),
            &g.sh_dc[i],
            &g.sh_rest[i * SH_REST..(i + 1) * SH_REST],
        ]
    }

    /// Compare Gaussian i's gradients; updates the largest error per group.
    pub fn compare_grads(
        got: &Gaussians,
        want: &Gaussians,
        i: usize,
        worst: &mut [f64; 6],
    ) -> Option<String> {
        let (a, b) = (groups(got, i), groups(want, i));
        let mut bad = None;
        for k in 0..6 {
            let zero = b[k].iter().all(|&x| x == 0.0);
            let diff: f64 = a[k]
                .iter()
                .zip(b[k])
                .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            let scale: f64 = b[k].iter().map(|&y| (y as f64).powi(2)).sum::<f64>().sqrt();
            // Exact zeros (culled, inactive SH) must stay exact.
            let err = if zero {
                if a[k].iter().all(|&x| x == 0.0) {
                    0.0
                } else {
                    f64::INFINITY
                }
            } else {
                diff / (scale + 1e-30)
            };
            worst[k] = worst[k].max(err);
            if (err.is_nan() || err > BWD_TOLERANCE) && bad.is_none() {
                bad = Some(format!(
                    "{} error {err:.3e} over {BWD_TOLERANCE:.0e}: gpu {:?} vs reference {:?}",
                    GROUP_NAMES[k], a[k], b[k]
                ));
            }
        }
        bad
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["sh_degree", "camera"])?;
        let sh_degree = case.u32_or("sh_degree", 3)?;
        let cam = case_camera_named(case.str_or("camera", "pinhole")?)?;
        let n = case.n;
        let g = case_gaussians(&case.data, n, case.seed, &cam)?;
        let grads = case_grads(n, case.seed);
        let d = DeviceGaussians::upload(ctx, "conformance gaussians", &g)?;
        let grad_buf = upload_grads(ctx, "conformance splat grads", &grads)?;
        // Sentinel-filled (the conformance context), so a missed write shows.
        let out = DeviceGaussians {
            len: n as u32,
            means: ctx.storage_buffer("d means", (n * 12).max(4))?,
            log_scales: ctx.storage_buffer("d log_scales", (n * 12).max(4))?,
            quats: ctx.storage_buffer("d quats", (n * 16).max(4))?,
            opacity_logits: ctx.storage_buffer("d opacity", (n * 4).max(4))?,
            sh_dc: ctx.storage_buffer("d sh_dc", (n * 12).max(4))?,
            sh_rest: ctx.storage_buffer("d sh_rest", (n * SH_REST as u64 * 4).max(4))?,
        };
        let mut batch = ctx.batch("splat_project_bwd conformance");
        record(&mut batch, &d, &cam, sh_degree, &grad_buf, &out)?;
        let read = out.read(&mut batch);
        let back = batch.finish()?;
        drop((d, grad_buf));
        let got = read.decode(&back);
        let mut report = CaseReport {
            elements: n,
            extreme_share: if case.data == "extremes" { 1.0 } else { 0.0 },
            ..Default::default()
        };
        let all: [&[f32]; 6] = [
            got.means.as_flattened(),
            got.log_scales.as_flattened(),
            got.quats.as_flattened(),
            &got.opacity_logits,
            got.sh_dc.as_flattened(),
            &got.sh_rest,
        ];
        for (k, v) in all.iter().enumerate() {
            if let Some(at) = v.iter().position(|x| x.to_bits() == SENTINEL) {
                report.mismatch = Some(format!(
                    "{} of Gaussian {} was never written (sentinel)",
                    GROUP_NAMES[k],
                    at / GROUP_FLOATS[k]
                ));
                return Ok(report);
            }
        }
        let c = CameraF64::new(&cam);
        let idx = sample(n);
        report.compared = idx.len() as u64;
        // The reference on the sampled Gaussians, in a zeroed layout.
        let mut want = g.zeros_like();
        let per: Vec<(usize, Option<GaussianGrad>)> = idx
            .par_iter()
            .map(|&i| (i, backward_one(&g, i, &c, sh_degree, &grads[i])))
            .collect();
        let mut visible = 0;
        for (i, gg) in per {
            visible += gg.is_some() as u64;
            store(&mut want, i, gg);
        }
        let mut worst = [0.0; 6];
        for &i in &idx {
            if let Some(m) = compare_grads(&got, &want, i, &mut worst) {
                report.mismatch = Some(format!("Gaussian {i}: {m}"));
                break;
            }
        }
        eprintln!(
            "    splat_project_bwd {}: {} compared ({visible} visible), largest relative errors {:?}",
            case.name,
            report.compared,
            GROUP_NAMES.iter().zip(worst).collect::<Vec<_>>()
        );
        if report.mismatch.is_none() && n > 0 && n <= 4096 {
            // The host wrapper (its own batch) gives the same bits.
            let again = project_backward(&Compute::Gpu(ctx.clone()), &g, &cam, sh_degree, &grads)?;
            if again != got {
                report.mismatch =
                    Some("project_backward() differs from record() in a batch".into());
            }
        }
        Ok(report)
    }
}

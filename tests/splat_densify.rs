//! Adaptive density control: a hand-made set of Gaussians whose fate is
//! known (clone, split, prune for each reason, keep), the children's
//! sampling, the moments, the opacity reset, the schedule, the statistics
//! against closed forms, and the device path against the reference.

mod common;

use omnisplat::gpu::Compute;
use omnisplat::kernels::splat_densify::{child_normal, DensifyReport};
use omnisplat::kernels::splat_densify_stats::splat_radius;
use omnisplat::splat::densify::{
    densify_device, densify_reference, record_reset_opacity, reset_opacity_reference,
    DensifyParams, DensifyStats, DeviceDensifyStats,
};
use omnisplat::splat::types::SH_REST;
use omnisplat::splat::{Camera, DeviceGaussians, Gaussians, Splat2d, Splat2dGrad};

/// Clone up to scale 0.1 (percent_dense 0.01 × 10), the world prune above 1.0.
const EXTENT: f32 = 10.0;
/// Past the first opacity reset: every prune applies.
const LATE: u32 = 3100;

fn logit(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

/// Gaussian `i` with uniform scale `scale`, opacity `opacity`, a
/// distinctive colour and SH rest, and a rotation.
fn push(g: &mut Gaussians, i: usize, scale: f32, opacity: f64) {
    g.means.push([i as f32, 0.5 * i as f32, -1.0]);
    g.log_scales
        .push([scale.ln(), scale.ln() - 0.3, scale.ln() - 0.6]);
    g.quats.push([0.9, 0.1 * i as f32, -0.2, 0.3]);
    g.opacity_logits.push(logit(opacity));
    g.sh_dc.push([i as f32, 1.0, -1.0]);
    g.sh_rest.extend((0..SH_REST).map(|k| (i * 100 + k) as f32));
}

/// Moments that differ per Gaussian and per group (value `scale (i + 1)`).
fn moments(g: &Gaussians, scale: f32) -> Gaussians {
    let mut m = g.zeros_like();
    for i in 0..g.len() {
        let x = scale * (i + 1) as f32;
        m.means[i] = [x; 3];
        m.log_scales[i] = [2.0 * x; 3];
        m.quats[i] = [3.0 * x; 4];
        m.opacity_logits[i] = 4.0 * x;
        m.sh_dc[i] = [5.0 * x; 3];
        m.sh_rest[i * SH_REST..(i + 1) * SH_REST].fill(6.0 * x);
    }
    m
}

const HIGH: f32 = 1e-3; // mean gradient above 0.0002
const LOW: f32 = 1e-4;

/// Ten Gaussians whose fate at iteration 3100 is known:
/// 0 small, high gradient: cloned (and kept)      1 small, low: kept
/// 2 large, high: split                           3 large, low: kept
/// 4 transparent: pruned                          5 over 1.0 in the world: pruned
/// 6 30 px on screen: pruned                      7 high gradient but never seen: kept
/// 8 small, high, transparent: pruned, clone too  9 scale 1.5, high: split (children 0.94 kept)
fn known() -> (Gaussians, DensifyStats) {
    let spec: [(f32, f64, f32, f32, f32); 10] = [
        // scale, opacity, mean gradient, views, max radius
        (0.05, 0.5, HIGH, 4.0, 5.0),
        (0.05, 0.5, LOW, 4.0, 5.0),
        (0.5, 0.5, HIGH, 4.0, 5.0),
        (0.5, 0.5, LOW, 4.0, 5.0),
        (0.05, 0.001, LOW, 4.0, 5.0),
        (2.0, 0.5, LOW, 4.0, 5.0),
        (0.05, 0.5, LOW, 4.0, 30.0),
        (0.05, 0.5, HIGH, 0.0, 0.0),
        (0.05, 0.001, HIGH, 4.0, 5.0),
        (1.5, 0.5, HIGH, 4.0, 5.0),
    ];
    let mut g = Gaussians::default();
    let mut stats = DensifyStats::zeros(spec.len());
    for (i, &(scale, opacity, grad, views, radius)) in spec.iter().enumerate() {
        push(&mut g, i, scale, opacity);
        let accum = if views > 0.0 { grad * views } else { 0.0 };
        stats.stats[i] = [accum, views, radius];
    }
    (g, stats)
}

fn densified(
    compute: &Compute,
    iteration: u32,
) -> (Gaussians, Gaussians, Gaussians, DensifyStats, DensifyReport) {
    let (mut g, mut stats) = known();
    let (mut m, mut v) = (moments(&g, 1e-3), moments(&g, 1e-6));
    let params = DensifyParams::default();
    let report = match compute {
        Compute::Cpu => densify_reference(
            &params, &mut g, &mut m, &mut v, &mut stats, iteration, EXTENT,
        )
        .unwrap(),
        Compute::Gpu(ctx) => {
            let mut dg = DeviceGaussians::upload(ctx, "g", &g).unwrap();
            let mut dm = DeviceGaussians::upload(ctx, "m", &m).unwrap();
            let mut dv = DeviceGaussians::upload(ctx, "v", &v).unwrap();
            let mut ds = DeviceDensifyStats::upload(ctx, &stats).unwrap();
            let report = densify_device(
                ctx, &params, &mut dg, &mut dm, &mut dv, &mut ds, iteration, EXTENT,
            )
            .unwrap();
            let mut batch = ctx.batch("read");
            let (a, b, c) = (
                dg.read(&mut batch),
                dm.read(&mut batch),
                dv.read(&mut batch),
            );
            let s = ds.read(&mut batch);
            let back = batch.finish().unwrap();
            (g, m, v) = (a.decode(&back), b.decode(&back), c.decode(&back));
            stats = ds.decode(&back, s);
            report
        }
    };
    (g, m, v, stats, report)
}

/// Densify `g` (moments zero, statistics `stats`) under `params` on `compute`.
fn densify_on(
    compute: &Compute,
    params: &DensifyParams,
    g: &Gaussians,
    stats: &DensifyStats,
) -> (Gaussians, DensifyReport) {
    let (mut g, mut stats) = (g.clone(), stats.clone());
    let (mut m, mut v) = (g.zeros_like(), g.zeros_like());
    match compute {
        Compute::Cpu => {
            let r = densify_reference(params, &mut g, &mut m, &mut v, &mut stats, LATE, EXTENT)
                .unwrap();
            (g, r)
        }
        Compute::Gpu(ctx) => {
            let mut dg = DeviceGaussians::upload(ctx, "g", &g).unwrap();
            let mut dm = DeviceGaussians::upload(ctx, "m", &m).unwrap();
            let mut dv = DeviceGaussians::upload(ctx, "v", &v).unwrap();
            let mut ds = DeviceDensifyStats::upload(ctx, &stats).unwrap();
            let r = densify_device(
                ctx, params, &mut dg, &mut dm, &mut dv, &mut ds, LATE, EXTENT,
            )
            .unwrap();
            let mut batch = ctx.batch("read");
            let a = dg.read(&mut batch);
            let back = batch.finish().unwrap();
            (a.decode(&back), r)
        }
    }
}

#[test]
fn a_cap_on_the_count_densifies_the_largest_gradients_first() {
    // 40 small opaque Gaussians (all clone when dense), mean gradients
    // rising 5 % apart from just above the threshold: uncapped all 40
    // clone; capped at 40 + 7, exactly the 7 with the largest gradients do.
    let n = 40;
    let mut g = Gaussians::default();
    let mut stats = DensifyStats::zeros(n);
    for i in 0..n {
        push(&mut g, i, 0.05, 0.5);
        let mean = 2.1e-4 * 1.05f32.powi(i as i32);
        stats.stats[i] = [mean * 3.0, 3.0, 2.0];
    }
    for compute in common::all_devices("densify cap") {
        let free = DensifyParams::default();
        let (_, r) = densify_on(&compute, &free, &g, &stats);
        assert_eq!((r.cloned, r.after), (n, 2 * n), "{}", dev(&compute));
        assert_eq!(r.grad_threshold, free.grad_threshold);
        let capped = DensifyParams {
            max_gaussians: Some(n as u32 + 7),
            ..free
        };
        let (out, r) = densify_on(&compute, &capped, &g, &stats);
        assert_eq!((r.cloned, r.after), (7, n + 7), "{}", dev(&compute));
        assert!(r.grad_threshold > free.grad_threshold);
        let clones: Vec<usize> = sources(&out)[n..].to_vec();
        assert_eq!(clones, (n - 7..n).collect::<Vec<_>>(), "{}", dev(&compute));
        // A cap below what is kept cannot be met by densifying less: prune only.
        let tight = DensifyParams {
            max_gaussians: Some(10),
            ..free
        };
        let (_, r) = densify_on(&compute, &tight, &g, &stats);
        assert_eq!((r.cloned, r.split, r.after), (0, 0, n), "{}", dev(&compute));
    }
    // Both paths choose the same threshold.
    let capped = DensifyParams {
        max_gaussians: Some(n as u32 + 7),
        ..DensifyParams::default()
    };
    let thresholds: Vec<f32> = common::all_devices("densify cap threshold")
        .iter()
        .map(|c| densify_on(c, &capped, &g, &stats).1.grad_threshold)
        .collect();
    assert!(
        thresholds.windows(2).all(|w| w[0] == w[1]),
        "{thresholds:?}"
    );
}

fn dev(c: &Compute) -> &'static str {
    match c {
        Compute::Cpu => "cpu",
        Compute::Gpu(_) => "gpu",
    }
}

/// Source Gaussian of each output, by its distinctive SH DC.
fn sources(g: &Gaussians) -> Vec<usize> {
    g.sh_dc.iter().map(|c| c[0] as usize).collect()
}

#[test]
fn known_pattern_clones_splits_and_prunes_exactly_the_expected_gaussians() {
    for compute in common::all_devices("densify known pattern") {
        let (g0, _) = known();
        let (g, m, v, stats, report) = densified(&compute, LATE);
        // Kept originals in order, the clone, then child 0 of 2 and 9, child 1 of 2 and 9.
        assert_eq!(
            sources(&g),
            vec![0, 1, 3, 7, 0, 2, 9, 2, 9],
            "{}",
            dev(&compute)
        );
        assert_eq!(
            report,
            DensifyReport {
                before: 10,
                cloned: 1,
                split: 2,
                pruned: 4,
                after: 9,
                grad_threshold: 0.0002,
            },
            "{}",
            dev(&compute)
        );
        // Kept and cloned Gaussians are exact copies (the clone's mean too).
        for (d, &s) in sources(&g).iter().enumerate().take(5) {
            assert_eq!(g.means[d], g0.means[s]);
            assert_eq!(g.log_scales[d], g0.log_scales[s]);
        }
        // Children: every group but the geometry copied, scales / 1.6.
        for (d, &s) in sources(&g).iter().enumerate().skip(5) {
            assert_eq!(g.quats[d], g0.quats[s]);
            assert_eq!(g.opacity_logits[d], g0.opacity_logits[s]);
            assert_eq!(
                &g.sh_rest[d * SH_REST..(d + 1) * SH_REST],
                &g0.sh_rest[s * SH_REST..(s + 1) * SH_REST]
            );
            for a in 0..3 {
                let ratio = (g.log_scales[d][a] - g0.log_scales[s][a]).exp();
                assert!(
                    (ratio - 1.0 / 1.6).abs() < 1e-6,
                    "child scale ratio {ratio}"
                );
            }
            assert_ne!(g.means[d], g0.means[s], "a child's mean is sampled");
        }
        assert_ne!(
            g.means[5], g.means[7],
            "the two children of one parent differ"
        );
        // Moments: kept keep theirs, new ones start at zero.
        let (m0, v0) = (moments(&g0, 1e-3), moments(&g0, 1e-6));
        for (d, &s) in sources(&g).iter().enumerate() {
            let kept = d < 4;
            let want = |x: f32| if kept { x } else { 0.0 };
            assert_eq!(m.means[d], m0.means[s].map(want), "m of output {d}");
            assert_eq!(
                v.sh_rest[d * SH_REST],
                want(v0.sh_rest[s * SH_REST]),
                "v of output {d}"
            );
            assert_eq!(m.opacity_logits[d], want(m0.opacity_logits[s]));
        }
        assert_eq!(stats, DensifyStats::zeros(9), "statistics reset");
    }
}

#[test]
fn before_the_first_reset_only_transparent_gaussians_are_pruned() {
    // At 600 the size prunes are off: 5 (world) and 6 (screen) stay, and
    // 9's children are kept as before.
    let (g, _, _, _, report) = densified(&Compute::Cpu, 600);
    assert_eq!(sources(&g), vec![0, 1, 3, 5, 6, 7, 0, 2, 9, 2, 9]);
    assert_eq!(report.pruned, 2);
}

#[test]
fn the_device_matches_the_reference_on_the_known_pattern() {
    let Some(gpu) = common::gpu_or_skip("densify device vs reference") else {
        return;
    };
    let (cg, cm, cv, _, cr) = densified(&Compute::Cpu, LATE);
    let (gg, gm, gv, _, gr) = densified(&gpu, LATE);
    assert_eq!(cr, gr);
    assert_eq!((&cm, &cv), (&gm, &gv), "moments bit for bit");
    assert_eq!(cg.log_scales, gg.log_scales);
    assert_eq!(cg.sh_rest, gg.sh_rest);
    for (a, b) in cg.means.iter().zip(&gg.means) {
        for k in 0..3 {
            assert!(
                (a[k] - b[k]).abs() <= 1e-5 * (1.0 + a[k].abs()),
                "means {a:?} vs {b:?}"
            );
        }
    }
}

#[test]
fn children_are_sampled_from_the_parent_gaussian() {
    // 4000 identical split parents: the children's offsets, rotated back
    // into the parent's frame, have the parent's per-axis variances.
    let n = 4000;
    let mut g = Gaussians::default();
    for i in 0..n {
        push(&mut g, 0, 0.5, 0.5);
        g.means[i] = [0.0; 3];
        g.log_scales[i] = [0.5f32.ln(), 0.25f32.ln(), 0.125f32.ln()];
        g.quats[i] = [0.8, 0.0, 0.6, 0.0]; // 73.7° about y
    }
    let mut stats = DensifyStats {
        stats: vec![[HIGH, 1.0, 0.0]; n],
    };
    let (mut m, mut v) = (g.zeros_like(), g.zeros_like());
    let mut out = g.clone();
    let r = densify_reference(
        &DensifyParams::default(),
        &mut out,
        &mut m,
        &mut v,
        &mut stats,
        600,
        EXTENT,
    )
    .unwrap();
    assert_eq!((r.split, r.after), (n, 2 * n));
    // Rotation of (0.8, 0, 0.6, 0): x' = (0.28 x + 0.96 z), z' = (-0.96 x + 0.28 z).
    let mut var = [0.0f64; 3];
    for p in &out.means {
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        let local = [0.28 * x - 0.96 * z, y, 0.96 * x + 0.28 * z];
        for a in 0..3 {
            var[a] += local[a] * local[a] / (2 * n) as f64;
        }
    }
    for (a, want) in [0.25f64, 0.0625, 0.015625].into_iter().enumerate() {
        assert!(
            (var[a] / want - 1.0).abs() < 0.06,
            "axis {a}: variance {} vs {want}",
            var[a]
        );
    }
    // The normals themselves: mean 0, variance 1.
    let z: Vec<f64> = (0..20_000u32)
        .map(|i| child_normal(7, i, i % 2, i % 3))
        .collect();
    let mean = z.iter().sum::<f64>() / z.len() as f64;
    let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / z.len() as f64;
    assert!(
        mean.abs() < 0.03 && (var - 1.0).abs() < 0.04,
        "mean {mean} var {var}"
    );
}

#[test]
fn densification_is_deterministic_and_seeded() {
    let run = |seed: u64, iteration: u32| {
        let (mut g, mut s) = known();
        let (mut m, mut v) = (g.zeros_like(), g.zeros_like());
        let p = DensifyParams {
            seed,
            ..Default::default()
        };
        densify_reference(&p, &mut g, &mut m, &mut v, &mut s, iteration, EXTENT).unwrap();
        g
    };
    assert_eq!(run(1, LATE), run(1, LATE));
    assert_ne!(run(1, LATE).means, run(2, LATE).means);
    assert_ne!(run(1, LATE).means, run(1, LATE + 100).means);
}

#[test]
fn opacity_reset_clamps_through_the_logit_and_zeroes_that_groups_moments() {
    for compute in common::all_devices("opacity reset") {
        let mut g = Gaussians::default();
        for (i, o) in [0.001, 0.01, 0.5, 0.999].into_iter().enumerate() {
            push(&mut g, i, 0.1, o);
        }
        let (mut m, mut v) = (moments(&g, 1e-3), moments(&g, 1e-6));
        let params = DensifyParams::default();
        let before = (g.clone(), m.clone());
        match &compute {
            Compute::Cpu => reset_opacity_reference(&params, &mut g, &mut m, &mut v).unwrap(),
            Compute::Gpu(ctx) => {
                let dg = DeviceGaussians::upload(ctx, "g", &g).unwrap();
                let dm = DeviceGaussians::upload(ctx, "m", &m).unwrap();
                let dv = DeviceGaussians::upload(ctx, "v", &v).unwrap();
                let mut batch = ctx.batch("reset");
                record_reset_opacity(&mut batch, &params, &dg, &dm, &dv).unwrap();
                let (a, b, c) = (
                    dg.read(&mut batch),
                    dm.read(&mut batch),
                    dv.read(&mut batch),
                );
                let back = batch.finish().unwrap();
                (g, m, v) = (a.decode(&back), b.decode(&back), c.decode(&back));
            }
        }
        let opacity: Vec<f64> = g
            .opacity_logits
            .iter()
            .map(|&x| 1.0 / (1.0 + (-x as f64).exp()))
            .collect();
        assert!(
            (opacity[0] - 0.001).abs() < 1e-7,
            "below 0.01 unchanged: {opacity:?}"
        );
        for o in &opacity[1..] {
            assert!((o - 0.01).abs() < 1e-7, "clamped to 0.01: {opacity:?}");
        }
        assert_eq!(m.opacity_logits, vec![0.0; 4]);
        assert_eq!(v.opacity_logits, vec![0.0; 4]);
        assert_eq!(m.means, before.1.means, "other groups' moments untouched");
        assert_eq!(g.sh_rest, before.0.sh_rest);
    }
}

#[test]
fn the_schedule_is_the_originals() {
    let p = DensifyParams::default();
    assert!(!p.densifies_at(500) && p.densifies_at(600) && !p.densifies_at(650));
    assert!(p.densifies_at(14_900) && !p.densifies_at(15_000));
    assert!(p.accumulates_at(14_999) && !p.accumulates_at(15_000));
    assert!(
        p.resets_opacity_at(3000) && p.resets_opacity_at(12_000) && !p.resets_opacity_at(15_000)
    );
    assert!(!p.resets_opacity_at(500));
    assert!(DensifyParams {
        white_background: true,
        ..p
    }
    .resets_opacity_at(500));
    assert_eq!(p.screen_size_at(3000), None);
    assert_eq!(p.screen_size_at(3100), Some(20.0));
}

#[test]
fn statistics_are_the_ndc_gradient_norm_count_and_three_sigma_radius() {
    let camera = Camera {
        width: 40,
        height: 32,
        fx: 30.0,
        fy: 30.0,
        cx: 20.0,
        cy: 16.0,
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
        model: omnisplat::splat::types::CameraModel::Pinhole,
    };
    // Covariance diag(4, 9): conic diag(1/4, 1/9); λ_max 9, radius 9.
    let visible = Splat2d {
        mean: [10.0, 10.0],
        conic: [0.25, 0.0, 1.0 / 9.0],
        depth: 2.0,
        colour: [0.5; 3],
        opacity: 0.5,
        extent: [6.0, 9.0],
    };
    let splats = [visible, Splat2d::default()];
    let g = Splat2dGrad {
        mean: [1e-4, -2e-4],
        ..Default::default()
    };
    let grads = [g, g];
    // |(1e-4 × 20, -2e-4 × 16)| = |(0.002, -0.0032)|.
    let want = (0.002f64.powi(2) + 0.0032f64.powi(2)).sqrt();
    for compute in common::all_devices("densify statistics") {
        let mut stats = DensifyStats {
            stats: vec![[0.0, 0.0, 2.0], [0.0, 0.0, 12.0]],
        };
        match &compute {
            Compute::Cpu => {
                for _ in 0..3 {
                    stats.accumulate(&splats, &grads, &camera).unwrap();
                }
            }
            Compute::Gpu(ctx) => {
                let ds = DeviceDensifyStats::upload(ctx, &stats).unwrap();
                let up = |b: &[u8]| ctx.upload_bytes("s", b).unwrap();
                let (s, gr) = (
                    up(bytemuck::cast_slice(&splats)),
                    up(bytemuck::cast_slice(&grads)),
                );
                let mut batch = ctx.batch("stats");
                for _ in 0..3 {
                    ds.record_accumulate(&mut batch, &s, &gr, &camera).unwrap();
                }
                let slot = ds.read(&mut batch);
                stats = ds.decode(&batch.finish().unwrap(), slot);
            }
        }
        let [accum, count, radius] = stats.stats[0];
        assert!(
            (accum as f64 / (3.0 * want) - 1.0).abs() < 1e-6,
            "{}: accum {accum}",
            dev(&compute)
        );
        assert_eq!(count, 3.0);
        assert!(
            (radius - 9.0).abs() < 1e-5,
            "{}: radius {radius}",
            dev(&compute)
        );
        assert_eq!(
            stats.stats[1],
            [0.0, 0.0, 12.0],
            "a culled splat is not counted"
        );
    }
    assert!((splat_radius(&visible) - 9.0).abs() < 1e-5);
}

#[test]
fn bad_arguments_are_invalid_not_panics() {
    let (mut g, mut s) = known();
    let (mut m, mut v) = (g.zeros_like(), g.zeros_like());
    let p = DensifyParams::default();
    assert!(densify_reference(&p, &mut g, &mut m, &mut v, &mut s, LATE, 0.0).is_err());
    assert!(densify_reference(&p, &mut g, &mut m, &mut v, &mut s, LATE, f32::NAN).is_err());
    let bad = DensifyParams { split_n: 0, ..p };
    assert!(densify_reference(&bad, &mut g, &mut m, &mut v, &mut s, LATE, EXTENT).is_err());
    let mut short = DensifyStats::zeros(3);
    assert!(densify_reference(&p, &mut g, &mut m, &mut v, &mut short, LATE, EXTENT).is_err());
    let (mut nan, mut s2) = known();
    nan.log_scales[3][1] = f32::NAN;
    assert!(densify_reference(&p, &mut nan, &mut m, &mut v, &mut s2, LATE, EXTENT).is_err());
    s2.stats[0][0] = f32::NAN;
    assert!(densify_reference(&p, &mut g, &mut m, &mut v, &mut s2, LATE, EXTENT).is_err());
    m.opacity_logits.pop();
    assert!(densify_reference(&p, &mut g, &mut m, &mut v, &mut s, LATE, EXTENT).is_err());
}

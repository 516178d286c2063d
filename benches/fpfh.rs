//! FPFH features (normals, SPFH, FPFH) and mutual descriptor matching, GPU
//! and CPU paths, on a synthetic scene and on the real scan pair in
//! `../shared/data/real-lidar-pair` when it is there (a SKIPPED line
//! otherwise). Each cloud also prints its valid descriptors, mutual
//! matches and, for the real pair, the share of matches that are inliers
//! of its ground-truth transform.
//!
//!     cargo bench --bench fpfh
//!     OMNISPLAT_BENCH_FPFH_POINTS=5000 cargo bench --bench fpfh   # smaller scene

mod common;

use std::path::{Path, PathBuf};

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::kernels::fpfh::{cases::scene, compute_features, FpfhParams};
use omnisplat::kernels::fpfh_match::match_features;

struct Pair {
    name: String,
    source: Vec<[f32; 3]>,
    target: Vec<[f32; 3]>,
    params: FpfhParams,
    /// `T_target_source`, to count ground-truth inliers of the matches.
    truth: Se3,
    inlier_m: f32,
}

fn shared_pair() -> Option<PathBuf> {
    let dir = std::env::var_os("OMNISPLAT_SHARED_DIR")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
        .join("data/real-lidar-pair");
    if dir.exists() {
        Some(dir)
    } else {
        println!(
            "SKIPPED: fpfh on the real pair: {} not present",
            dir.display()
        );
        None
    }
}

fn real_pair(voxel: f32) -> Option<Pair> {
    let dir = shared_pair()?;
    let pair = omnisplat::io::scan_pair::read_scan_pair(&dir).expect("the real pair reads");
    let thin = |points: &[DVec3]| -> Vec<[f32; 3]> {
        omnisplat::lidar::voxel_map::voxel_downsample(points, voxel as f64)
            .iter()
            .map(|p| p.as_vec3().to_array())
            .collect()
    };
    let truth = pair.target_from_source;
    Some(Pair {
        name: format!("real_pair_voxel_{voxel}"),
        source: thin(&pair.source),
        target: thin(&pair.target),
        params: FpfhParams::for_voxel(voxel),
        truth,
        inlier_m: 1.5 * voxel,
    })
}

/// The synthetic scene and a rigidly moved copy of it (a second draw, so
/// no point repeats), at Open3D's radii for its spacing.
fn synthetic_pair(n: u64) -> Pair {
    // The scene covers about 28 m²: spacing ≈ sqrt(28 / n).
    let spacing = (28.0 / n as f32).sqrt();
    let truth = Se3::new(DQuat::from_rotation_z(0.5), DVec3::new(1.0, -2.0, 0.3));
    let target = scene(n, 2, 0.003)
        .iter()
        .map(|p| {
            let q = truth.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            q.as_vec3().to_array()
        })
        .collect();
    let mut params = FpfhParams::for_voxel(spacing);
    params.viewpoint = [2.0, 2.0, 8.0];
    Pair {
        name: format!("scene_{n}"),
        source: scene(n, 1, 0.003),
        target,
        params,
        truth,
        inlier_m: 1.5 * spacing,
    }
}

/// Open3D's normals and FPFH on the same points (`benches/peers/fpfh_peer.py`,
/// when `open3d` imports), against the CPU path's.
fn open3d_peer(pair: &Pair) {
    let f = compute_features(&omnisplat::gpu::Compute::Cpu, &pair.source, &pair.params)
        .expect("features");
    let mut bytes = (pair.source.len() as u32).to_le_bytes().to_vec();
    for v in pair
        .source
        .iter()
        .flatten()
        .chain(f.normals.iter().flatten())
        .chain(f.descriptors.iter().flatten())
    {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let path = std::env::temp_dir().join(format!("omnisplat-fpfh-{}.bin", pair.name));
    std::fs::write(&path, bytes).expect("write the cloud for the peer");
    let p = &pair.params;
    let mut args = vec![
        path.to_string_lossy().into_owned(),
        p.normal_radius.to_string(),
        p.normal_max_nn.to_string(),
        p.feature_radius.to_string(),
        p.feature_max_nn.to_string(),
    ];
    args.extend(p.viewpoint.iter().map(|v| v.to_string()));
    print!("{}: ", pair.name);
    common::run_peer("benches/peers/fpfh_peer.py", "open3d", "open3d", &args);
}

fn bench(c: &mut Criterion) {
    let n = common::env_or("OMNISPLAT_BENCH_FPFH_POINTS", 20_000) as u64;
    let devices = common::devices("cpu reference");
    let pairs: Vec<Pair> = std::iter::once(synthetic_pair(n))
        .chain(real_pair(0.25))
        .collect();
    for pair in &pairs {
        open3d_peer(pair);
        let mut group = c.benchmark_group(format!(
            "fpfh_{}_{}x{}",
            pair.name,
            pair.source.len(),
            pair.target.len()
        ));
        group.sample_size(10);
        group.throughput(Throughput::Elements(pair.source.len() as u64));
        for (name, dev) in &devices {
            let fs = compute_features(dev, &pair.source, &pair.params).expect("features");
            let ft = compute_features(dev, &pair.target, &pair.params).expect("features");
            let matches =
                match_features(dev, &fs.descriptors, &ft.descriptors, true).expect("matches");
            let inliers = matches
                .iter()
                .filter(|&&(i, j)| {
                    let s = pair.source[i as usize];
                    let p = pair.truth.transform_point(DVec3::new(
                        s[0] as f64,
                        s[1] as f64,
                        s[2] as f64,
                    ));
                    let t = pair.target[j as usize];
                    (p - DVec3::new(t[0] as f64, t[1] as f64, t[2] as f64)).length()
                        <= pair.inlier_m as f64
                })
                .count();
            println!(
                "{} {name}: {} / {} valid descriptors, {} mutual matches, {inliers} ground-truth inliers ({:.1} %)",
                pair.name,
                fs.valid.iter().filter(|&&v| v).count(),
                ft.valid.iter().filter(|&&v| v).count(),
                matches.len(),
                100.0 * inliers as f64 / matches.len().max(1) as f64
            );
            group.bench_function(format!("features {name}"), |b| {
                b.iter(|| compute_features(dev, &pair.source, &pair.params).expect("features"))
            });
            group.bench_function(format!("mutual match {name}"), |b| {
                b.iter(|| {
                    match_features(dev, &fs.descriptors, &ft.descriptors, true).expect("matches")
                })
            });
            common::report_traffic(&format!("{} features {name}", pair.name), dev, || {
                compute_features(dev, &pair.source, &pair.params).expect("features");
            });
            common::report_traffic(&format!("{} mutual match {name}", pair.name), dev, || {
                match_features(dev, &fs.descriptors, &ft.descriptors, true).expect("matches");
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);

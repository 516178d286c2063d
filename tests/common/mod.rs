//! Shared by the integration tests: the GPU context, pycolmap and the real
//! data in `../shared/data`, each with a visible skip when it is missing.

#![allow(dead_code)]

use std::path::PathBuf;

use omnisplat::gpu::{Compute, DeviceChoice, GpuOptions};
use omnisplat::Error;

/// The GPU path when an adapter exists. Without one this prints a SKIPPED
/// line and returns None, unless OMNISPLAT_REQUIRE_GPU=1 makes it a failure.
pub fn gpu_or_skip(test: &str) -> Option<Compute> {
    gpu_with_or_skip(
        test,
        GpuOptions {
            sentinel: Some(0xDEAD_BEEF),
            ..Default::default()
        },
    )
}

/// As [`gpu_or_skip`] with `options` (e.g. no sentinel, whose source
/// buffer a memory measurement would count).
pub fn gpu_with_or_skip(test: &str, options: GpuOptions) -> Option<Compute> {
    match Compute::open_with(DeviceChoice::Gpu, options) {
        Ok(c) => Some(c),
        Err(Error::NoAdapter(why))
            if std::env::var("OMNISPLAT_REQUIRE_GPU").as_deref() != Ok("1") =>
        {
            eprintln!("SKIPPED: {test} on GPU: no adapter ({why})");
            None
        }
        Err(e) => panic!("{test}: GPU required (OMNISPLAT_REQUIRE_GPU=1) but: {e}"),
    }
}

/// The CPU path, plus the GPU path when there is one.
pub fn all_devices(test: &str) -> Vec<Compute> {
    let mut v = vec![Compute::Cpu];
    v.extend(gpu_or_skip(test));
    v
}

/// Run a pycolmap (COLMAP's own reader) script on `arg` and return its
/// stdout. Without pycolmap this prints a SKIPPED line and returns None,
/// unless OMNISPLAT_REQUIRE_PYCOLMAP=1 (set by `.ci/run`) makes it a failure.
pub fn pycolmap(test: &str, script: &str, arg: &std::path::Path) -> Option<String> {
    use std::process::Command;
    let available = Command::new("python3")
        .args(["-c", "import pycolmap"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !available {
        if std::env::var("OMNISPLAT_REQUIRE_PYCOLMAP").as_deref() == Ok("1") {
            panic!("{test}: pycolmap is required (OMNISPLAT_REQUIRE_PYCOLMAP=1) but cannot be imported");
        }
        eprintln!("SKIPPED: {test}: pycolmap is not installed (pip install pycolmap)");
        return None;
    }
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(arg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{test}: pycolmap failed on {}: {}",
        arg.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    Some(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The project's shared folder: `$OMNISPLAT_SHARED_DIR` when set (a checkout
/// that is not beside `shared/`, such as a worktree elsewhere), otherwise
/// `shared/` beside the repository root.
pub fn shared_dir() -> PathBuf {
    std::env::var_os("OMNISPLAT_SHARED_DIR")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

/// `<shared>/data/<what>` (a file or folder of the real data) when it is
/// there. Without it this prints `SKIPPED: <test>: ../shared/data/<what> not
/// present` and returns None, unless OMNISPLAT_REQUIRE_SHARED=1 (set by
/// `.ci/run` when `../shared/data` exists) makes it a failure, so a CI run
/// that has the data cannot pass by skipping the tests that read it.
pub fn shared_data_or_skip(test: &str, what: &str) -> Option<PathBuf> {
    let path = shared_dir().join("data").join(what);
    if path.exists() {
        return Some(path);
    }
    if std::env::var("OMNISPLAT_REQUIRE_SHARED").as_deref() == Ok("1") {
        panic!(
            "{test}: ../shared/data/{what} is required (OMNISPLAT_REQUIRE_SHARED=1) but {} is not there",
            path.display()
        );
    }
    // Straight to the process's stderr, not through eprintln!, which the
    // test harness captures and drops for a passing test: a skip should show
    // in a plain `cargo test` log.
    use std::io::Write as _;
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: {test}: ../shared/data/{what} not present (looked for {})",
        path.display()
    );
    None
}

/// The real scan pair (`real-lidar-pair`: source, target, and the truth
/// `T_target_source`) when it is there; the skip as [`shared_data_or_skip`].
pub fn real_lidar_pair(
    test: &str,
) -> Option<(
    Vec<glam::DVec3>,
    Vec<glam::DVec3>,
    omnisplat::geometry::pose::Se3,
)> {
    let dir = shared_data_or_skip(test, "real-lidar-pair")?;
    let pair = omnisplat::io::scan_pair::read_scan_pair(&dir).unwrap();
    Some((pair.source, pair.target, pair.target_from_source))
}

/// The points3D a training test starts from: each of `means` pushed off by
/// up to 8 cm (a fixed pattern per point and axis), grey, ids from 1.
pub fn jittered_points(means: &[[f32; 3]]) -> Vec<omnisplat::io::colmap::Point3D> {
    means
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let jitter = |j: usize| 0.08 * (((i * 7 + j * 3) % 5) as f64 / 4.0 - 0.5);
            omnisplat::io::colmap::Point3D {
                id: i as u64 + 1,
                xyz: glam::DVec3::new(
                    m[0] as f64 + jitter(0),
                    m[1] as f64 + jitter(1),
                    m[2] as f64 + jitter(2),
                ),
                rgb: [128, 128, 128],
                error: -1.0,
                track: Vec::new(),
            }
        })
        .collect()
}

/// `iterations` steps of a trainer over `train` of `views`: (first logged
/// loss, last logged loss, the trained model).
pub fn train_steps(
    compute: &Compute,
    views: &[omnisplat::splat::View],
    train: Vec<usize>,
    init: omnisplat::splat::Model,
    params: omnisplat::splat::train::TrainParams,
    spatial_scale: f32,
) -> (f64, f64, omnisplat::splat::Model) {
    let iterations = params.iterations;
    let mut t =
        omnisplat::splat::train::Trainer::new(compute, views, train, init, params, spatial_scale)
            .unwrap();
    let mut losses = Vec::new();
    for _ in 0..iterations {
        if let Some(row) = t.step().unwrap() {
            losses.push(row.loss);
        }
    }
    (losses[0], *losses.last().unwrap(), t.model().unwrap())
}

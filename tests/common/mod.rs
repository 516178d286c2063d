//! Shared by the integration tests: the GPU context (or a visible skip).

#![allow(dead_code)]

use omnisplat::gpu::{Compute, DeviceChoice, GpuOptions};
use omnisplat::Error;

/// The GPU path when an adapter exists. Without one this prints a SKIPPED
/// line and returns None, unless OMNISPLAT_REQUIRE_GPU=1 makes it a failure.
pub fn gpu_or_skip(test: &str) -> Option<Compute> {
    let options = GpuOptions {
        sentinel: Some(0xDEAD_BEEF),
        ..Default::default()
    };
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

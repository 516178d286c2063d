//! The binary as a user runs it: exit codes, messages, outputs.

use std::process::Command;

use omnisplat::io::image::save_png;
use omnisplat::kernels::conformance::case_image;

fn omnisplat() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_omnisplat"));
    c.env("RUST_LOG", "warn");
    c
}

#[test]
fn info_on_cpu_says_so() {
    let out = omnisplat()
        .args(["info", "--device", "cpu"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("cpu"));
}

#[test]
fn info_json_on_the_default_device_parses() {
    let out = omnisplat().args(["info", "--json"]).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["name"].is_string() && v["software"].is_boolean(), "{v}");
}

#[test]
fn cubemap_converts_a_file_and_reports_bad_input_with_exit_1() {
    let dir = tempfile::tempdir().unwrap();
    let erp = dir.path().join("pano.png");
    save_png(&erp, &case_image(128, 64, "smooth", 1).unwrap()).unwrap();
    let out = dir.path().join("faces");
    let status = omnisplat()
        .args([
            "cubemap",
            "--device",
            "cpu",
            "--face-size",
            "24",
            "--filter",
            "nearest",
            "--input",
        ])
        .arg(&erp)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    for f in ["F", "R", "B", "L", "U", "D"] {
        let img = image::open(out.join(format!("pano_{f}.png"))).unwrap();
        assert_eq!(img.width(), 24);
    }

    let bad = dir.path().join("bad.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff\xe0 truncated jpeg").unwrap();
    let run = omnisplat()
        .args(["cubemap", "--device", "cpu", "--input"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.path().join("bad_out"))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("bad.jpg") && stderr.starts_with("error:"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    let run = omnisplat()
        .args(["cubemap", "--device", "cpu", "--face-size", "0", "--input"])
        .arg(&erp)
        .arg("--out")
        .arg(dir.path().join("zero"))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("face size"));
}

#[test]
fn synth_then_run_then_run_again() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log");
    let out = omnisplat()
        .args(["synth", "--frames", "2", "--erp-width", "64", "--out"])
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(log.join("stitching/000001.png").exists() && log.join("gt/rig_frames.tum").exists());
    let run = |args: &[&str]| {
        omnisplat()
            .args(["--device", "cpu", "run", "--no-sfm", "--log"])
            .arg(&log)
            .arg("--out")
            .arg(dir.path().join("run"))
            .args(args)
            .output()
            .unwrap()
    };
    let first = run(&[]);
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    let table = String::from_utf8_lossy(&first.stdout);
    assert!(
        table.contains("ingest") && table.contains("cubemap") && table.contains("ran"),
        "{table}"
    );
    let second = run(&[]);
    let table = String::from_utf8_lossy(&second.stdout);
    assert!(!table.contains(" ran "), "{table}");
    // --dense-voxel reaches lidar-map, and colorize colours that map; then
    // back to the default for the commands below.
    let coarse = run(&["--dense-voxel", "0.5"]);
    assert!(
        coarse.status.success(),
        "{}",
        String::from_utf8_lossy(&coarse.stderr)
    );
    let record = |stage: &str| -> omnisplat::artifacts::StageRecord {
        let path = dir.path().join("run").join(stage).join("stage.json");
        serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
    };
    let (lidar, colour) = (record("lidar-map"), record("colorize"));
    assert_eq!(lidar.parameters["dense_map"]["voxel_m"], 0.5);
    assert_eq!(
        colour.counts["map_points"],
        lidar.counts["dense_map_points"]
    );
    assert!(run(&[]).status.success());
    assert_eq!(record("lidar-map").parameters["dense_map"]["voxel_m"], 0.05);
    // The keyframes stage on its own, over the same run folder: with the
    // parameters `run` used it is the same stage, and reused.
    let same = omnisplat()
        .args(["--device", "cpu", "keyframes", "--run"])
        .arg(dir.path().join("run"))
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&same.stdout);
    assert!(
        same.status.success() && said.contains("keyframes: up to date"),
        "{said}{}",
        String::from_utf8_lossy(&same.stderr)
    );
    let keys = omnisplat()
        .args([
            "--device",
            "cpu",
            "keyframes",
            "--method",
            "motion",
            "--run",
        ])
        .arg(dir.path().join("run"))
        .output()
        .unwrap();
    assert!(
        keys.status.success(),
        "{}",
        String::from_utf8_lossy(&keys.stderr)
    );
    assert!(String::from_utf8_lossy(&keys.stdout).contains("keyframes of 2 frames"));
    // SfM on 16 px faces cannot initialise: a clear error, a non-zero exit.
    let sfm = omnisplat()
        .args(["--device", "cpu", "sfm", "--run"])
        .arg(dir.path().join("run"))
        .output()
        .unwrap();
    assert_eq!(sfm.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&sfm.stderr).contains("initialise"),
        "{}",
        String::from_utf8_lossy(&sfm.stderr)
    );
    // Inside `run` too, and again when the failed stage is reused.
    for want in ["initialise", "up to date"] {
        let with_sfm = omnisplat()
            .args(["--device", "cpu", "run", "--log"])
            .arg(&log)
            .arg("--out")
            .arg(dir.path().join("run"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&with_sfm.stderr);
        assert_eq!(with_sfm.status.code(), Some(1), "{err}");
        assert!(err.contains(want) && err.contains("initialise"), "{err}");
    }
    let bad = omnisplat()
        .args(["run", "--log", "/nonexistent/log", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent/log"));
}

/// A run folder made with relative paths works from another directory: the
/// stages record absolute paths (the log's frames and scans in
/// `ingest/log.json`, input digests in `stage.json`), so `lidar-map` and
/// `keyframes` started elsewhere find the log's files.
#[test]
fn a_run_folder_made_with_relative_paths_works_from_another_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let work = tmp.path().join("work");
    let elsewhere = tmp.path().join("elsewhere");
    std::fs::create_dir_all(&work).unwrap();
    std::fs::create_dir_all(&elsewhere).unwrap();
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        out
    };
    let at = |dir: &std::path::Path, args: &[&str]| {
        ok(omnisplat()
            .current_dir(dir)
            .args(["--device", "cpu"])
            .args(args)
            .output()
            .unwrap())
    };
    at(
        &work,
        &[
            "synth",
            "--frames",
            "2",
            "--erp-width",
            "64",
            "--out",
            "log",
        ],
    );
    at(&work, &["ingest", "--log", "log", "--out", "run/ingest"]);
    let log = std::fs::canonicalize(work.join("log")).unwrap();
    let ingested = omnisplat::stages::ingest::load(&work.join("run/ingest")).unwrap();
    assert_eq!(ingested.log.root, log);
    assert!(ingested.log.scans.iter().all(|s| s.path.is_absolute()));

    let lidar_map = ["lidar-map", "--run", "../work/run"];
    let with_truth = ["--ground-truth", "../work/log/gt/rig_scans.tum"];
    let lidar_map_record = || -> omnisplat::artifacts::StageRecord {
        serde_json::from_slice(&std::fs::read(work.join("run/lidar-map/stage.json")).unwrap())
            .unwrap()
    };
    at(&elsewhere, &[&lidar_map[..], &with_truth[..]].concat());
    let record = lidar_map_record();
    assert_eq!(record.counts["scans"], 2);
    // The dense map's voxel is a flag: coarser gives fewer points, and a
    // voxel that is not a positive length is a clear error.
    let dense =
        |r: &omnisplat::artifacts::StageRecord| r.counts["dense_map_points"].as_u64().unwrap();
    let fine = dense(&record);
    at(
        &elsewhere,
        &[&lidar_map[..], &["--dense-voxel", "0.5"]].concat(),
    );
    let coarse = lidar_map_record();
    assert!(
        dense(&coarse) > 0 && dense(&coarse) < fine,
        "{} vs {fine}",
        dense(&coarse)
    );
    let bad = omnisplat()
        .current_dir(&elsewhere)
        .args(["--device", "cpu"])
        .args(lidar_map)
        .args(["--dense-voxel", "0"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("dense map voxel"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    // Restore the default map for the stages below.
    at(&elsewhere, &[&lidar_map[..], &with_truth[..]].concat());
    assert_eq!(
        record.inputs[0].path,
        log.join("gt/rig_scans.tum").display().to_string()
    );
    let keys = at(&elsewhere, &["keyframes", "--run", "../work/run"]);
    assert!(String::from_utf8_lossy(&keys.stdout).contains("keyframes of 2 frames"));

    // The cubemap stage names its sources absolute in cameras.json and stage.json.
    at(
        &elsewhere,
        &[
            "cubemap",
            "--input",
            "../work/log/stitching",
            "--out",
            "cube",
        ],
    );
    let cameras: serde_json::Value =
        serde_json::from_slice(&std::fs::read(elsewhere.join("cube/cameras.json")).unwrap())
            .unwrap();
    let source = log.join("stitching/000000.png").display().to_string();
    assert_eq!(cameras["frames"][0]["source"], source.as_str());
    let record: omnisplat::artifacts::StageRecord =
        serde_json::from_slice(&std::fs::read(elsewhere.join("cube/stage.json")).unwrap()).unwrap();
    assert_eq!(record.inputs[0].path, source);
}

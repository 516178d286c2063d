//! Ingestion, the run folder contract, resume, fault recovery and bad logs.

use std::path::{Path, PathBuf};
use std::process::Command;

use omnisplat::artifacts::StageRecord;
use omnisplat::gpu::Compute;
use omnisplat::io::pointcloud::{read_scan, write_scan, PcdEncoding, ScanFormat};
use omnisplat::kernels::erp_cubemap::Filter;
use omnisplat::log;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::stages::ingest::{self, IngestParams};
use omnisplat::synth::{self, SynthParams};

fn small_log(dir: &Path, frames: u32) {
    let mut p = SynthParams {
        frames,
        erp_width: 128,
        seed: 2,
        gt_samples_per_m2: 0.2,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 360;
    synth::run(&p, dir).unwrap();
}

fn options(log: &Path, out: &Path) -> RunOptions {
    RunOptions {
        log: log.to_path_buf(),
        out: out.to_path_buf(),
        ingest: IngestParams::default(),
        face_size: Some(16),
        filter: Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: Some(log.join("gt/rig_scans.tum")),
        colorize: Default::default(),
        gt_colours: Some(log.join("gt/surface_samples.ply")),
        prism: Default::default(),
        keyframes: Default::default(),
        sfm: None,
        align: Default::default(),
        ground_truth_frames: None,
        train: None,
    }
}

fn record(stage_dir: &Path) -> StageRecord {
    serde_json::from_slice(&std::fs::read(stage_dir.join("stage.json")).unwrap()).unwrap()
}

fn ingest_err(log: &Path) -> String {
    let out = log.parent().unwrap().join("ingest-out");
    match ingest::run(&Compute::Cpu, log, &IngestParams::default(), &out) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("ingest of a bad log succeeded"),
    }
}

#[test]
fn run_writes_every_stage_and_resumes_only_what_changed() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    small_log(&log_dir, 3);
    let run_dir = tmp.path().join("run");
    let first = pipeline::run(&Compute::Cpu, &options(&log_dir, &run_dir)).unwrap();
    let statuses = |r: &pipeline::RunSummary| r.stages.iter().map(|s| s.status).collect::<Vec<_>>();
    assert_eq!(statuses(&first), ["ran"; 6]);
    for stage in [
        "ingest",
        "cubemap",
        "lidar-map",
        "keyframes",
        "colorize",
        "prism",
    ] {
        let r = record(&run_dir.join(stage));
        assert!(
            !r.outputs.is_empty() && r.fingerprint.len() == 64,
            "{stage}"
        );
        for o in &r.outputs {
            assert!(run_dir.join(stage).join(&o.path).exists());
        }
    }
    assert!(run_dir.join("run.json").exists());
    assert!(
        run_dir.join("ingest/pairs.csv").exists() && run_dir.join("cubemap/faces.csv").exists()
    );
    assert_eq!(record(&run_dir.join("ingest")).counts["pairs"], 3);

    let again = pipeline::run(&Compute::Cpu, &options(&log_dir, &run_dir)).unwrap();
    assert_eq!(statuses(&again), ["up to date"; 6]);

    // A changed parameter re-runs its stage only.
    let mut o = options(&log_dir, &run_dir);
    o.face_size = Some(20);
    let third = pipeline::run(&Compute::Cpu, &o).unwrap();
    assert_eq!(
        statuses(&third),
        [
            "up to date",
            "up to date",
            "up to date",
            "ran",
            "up to date",
            "up to date"
        ]
    );

    // A changed map re-runs what reads it (colorize, and PRISM when the
    // colours change), not the overlap keyframes or their cube faces.
    let mut o = options(&log_dir, &run_dir);
    o.face_size = Some(20);
    o.odometry.max_points_per_voxel = 19;
    let map = pipeline::run(&Compute::Cpu, &o).unwrap();
    assert_eq!(
        statuses(&map)[..5],
        ["up to date", "ran", "up to date", "up to date", "ran"]
    );
    // Motion keyframes read the map: they, and the faces of the keyframes, re-run with it.
    o.keyframes.method = omnisplat::stages::keyframes::KeyframeMethod::Motion;
    pipeline::run(&Compute::Cpu, &o).unwrap();
    o.odometry.max_points_per_voxel = 18;
    let motion = pipeline::run(&Compute::Cpu, &o).unwrap();
    assert_eq!(
        statuses(&motion)[..5],
        ["up to date", "ran", "ran", "ran", "ran"]
    );
    let mut o = options(&log_dir, &run_dir);
    o.face_size = Some(20);

    // A changed input re-runs everything downstream of it.
    let frame = log_dir.join("stitching/000001.png");
    let mut img = image::open(&frame).unwrap().to_rgb8();
    img.put_pixel(3, 3, image::Rgb([255, 0, 255]));
    img.save(&frame).unwrap();
    let fourth = pipeline::run(&Compute::Cpu, &o).unwrap();
    // PRISM reads the coloured map by content: it reruns only if a colour changed.
    assert_eq!(statuses(&fourth)[..5], ["ran"; 5]);

    // A damaged output is detected and recomputed.
    std::fs::write(run_dir.join("cubemap/000000_F.png"), b"garbage").unwrap();
    let fifth = pipeline::run(&Compute::Cpu, &o).unwrap();
    assert_eq!(
        statuses(&fifth),
        [
            "up to date",
            "up to date",
            "up to date",
            "ran",
            "up to date",
            "up to date"
        ]
    );
}

#[test]
fn same_log_same_artifacts_on_the_cpu_path() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    small_log(&log_dir, 2);
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    pipeline::run(&Compute::Cpu, &options(&log_dir, &a)).unwrap();
    pipeline::run(&Compute::Cpu, &options(&log_dir, &b)).unwrap();
    for stage in [
        "ingest",
        "cubemap",
        "lidar-map",
        "keyframes",
        "colorize",
        "prism",
    ] {
        let (ra, rb) = (record(&a.join(stage)), record(&b.join(stage)));
        // PRISM's input lives inside the run folder, so its path (part of the
        // fingerprint) differs between the two runs; its outputs must not.
        if stage != "prism" {
            assert_eq!(ra.fingerprint, rb.fingerprint, "{stage}");
        }
        let digests = |r: &StageRecord| {
            r.outputs
                .iter()
                .map(|o| (o.path.clone(), o.sha256.clone()))
                .collect::<Vec<_>>()
        };
        // log.json and the CSVs hold absolute paths of the same log: identical too.
        assert_eq!(digests(&ra), digests(&rb), "{stage} outputs differ");
    }
}

fn omnisplat() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_omnisplat"));
    c.env("RUST_LOG", "warn").args(["--device", "cpu"]);
    c
}

#[test]
fn a_run_killed_mid_stage_recovers_without_corrupt_artifacts() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    small_log(&log_dir, 3);
    let run_dir = tmp.path().join("run");
    let run = |fault: Option<&str>, face: &str| {
        let mut c = omnisplat();
        c.args(["run", "--no-sfm", "--face-size", face, "--log"])
            .arg(&log_dir)
            .arg("--out")
            .arg(&run_dir);
        if let Some(f) = fault {
            c.env("OMNISPLAT_FAULT", f);
        }
        c.output().unwrap()
    };
    // Killed after 5 of the 20 cubemap outputs, on the first run.
    let killed = run(Some("cubemap:5"), "16");
    assert!(!killed.status.success());
    assert!(run_dir.join("cubemap.partial").exists());
    assert!(
        !run_dir.join("cubemap").exists(),
        "a partial stage was published"
    );
    assert!(
        record(&run_dir.join("ingest")).outputs.len() >= 4,
        "ingest finished before the kill"
    );
    let ok = run(None, "16");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(!run_dir.join("cubemap.partial").exists());
    let good = record(&run_dir.join("cubemap"));

    // Killed while replacing a complete stage: the old one stays intact.
    let killed = run(Some("cubemap:7"), "24");
    assert!(!killed.status.success());
    assert!(
        omnisplat::artifacts::up_to_date(&run_dir.join("cubemap"), &good.fingerprint).is_some()
    );
    let ok = run(None, "24");
    assert!(ok.status.success());
    let after = record(&run_dir.join("cubemap"));
    assert_ne!(after.fingerprint, good.fingerprint);
    assert!(
        omnisplat::artifacts::up_to_date(&run_dir.join("cubemap"), &after.fingerprint).is_some()
    );
}

/// Paths are written into the ingest tables as they are: a log folder whose
/// name holds a comma and a quote gives quoted fields that read back whole.
#[test]
fn csv_tables_quote_paths_with_commas_and_quotes() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("drive 3, \"left\"");
    small_log(&log_dir, 2);
    let out = tmp.path().join("ingest");
    let (ingested, _) =
        ingest::run(&Compute::Cpu, &log_dir, &IngestParams::default(), &out).unwrap();
    let column = |file: &str, name: &str| -> Vec<String> {
        let mut r = csv::Reader::from_path(out.join(file)).unwrap();
        let at = r.headers().unwrap().iter().position(|h| h == name).unwrap();
        r.records()
            .map(|row| row.unwrap()[at].to_string())
            .collect()
    };
    let want = |paths: Vec<&Path>| -> Vec<String> {
        paths.iter().map(|p| p.display().to_string()).collect()
    };
    let frames = column("frames.csv", "path");
    assert!(frames[0].contains("drive 3, \"left\""), "{frames:?}");
    assert_eq!(
        frames,
        want(
            ingested
                .log
                .frames
                .iter()
                .map(|f| f.path.as_path())
                .collect()
        )
    );
    assert_eq!(
        column("scans.csv", "path"),
        want(
            ingested
                .log
                .scans
                .iter()
                .map(|s| s.path.as_path())
                .collect()
        )
    );
}

/// What keyframes and colorize read of lidar-map: `trajectory.json` holds
/// the poses of `trajectory.tum`; a damaged one is an error naming it.
#[test]
fn the_lidar_map_trajectory_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    small_log(&log_dir, 2);
    let run_dir = tmp.path().join("run");
    pipeline::run(&Compute::Cpu, &options(&log_dir, &run_dir)).unwrap();
    let json = run_dir.join("lidar-map/trajectory.json");
    let poses = omnisplat::stages::lidar_map::read_trajectory(&json).unwrap();
    let tum =
        omnisplat::io::trajectory::read_tum(&run_dir.join("lidar-map/trajectory.tum")).unwrap();
    assert_eq!(poses.len(), 2);
    for ((t, p), (t_tum, p_tum)) in poses.iter().zip(&tum) {
        assert_eq!(t, t_tum);
        assert!((p.translation - p_tum.translation).length() < 1e-8);
    }
    std::fs::write(&json, b"[{\"timestamp_ns\": 1}]").unwrap();
    let e = omnisplat::stages::lidar_map::read_trajectory(&json)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("trajectory.json") && e.contains("not a lidar-map trajectory"),
        "{e}"
    );
}

#[test]
fn manifest_logs_with_every_scan_format_ingest() {
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    small_log(&src, 4);
    let dst = tmp.path().join("generic");
    std::fs::create_dir_all(dst.join("frames")).unwrap();
    std::fs::create_dir_all(dst.join("lidar")).unwrap();
    let formats = [
        ("pcd", ScanFormat::Pcd(PcdEncoding::BinaryCompressed)),
        ("ply", ScanFormat::Ply),
        ("bin", ScanFormat::KittiBin),
        ("las", ScanFormat::Las),
    ];
    let mut scan_ts = String::new();
    let src_log = log::open(&src).unwrap();
    for (i, (ext, fmt)) in formats.iter().enumerate() {
        std::fs::copy(
            &src_log.frames[i].path,
            dst.join(format!("frames/f{i}.png")),
        )
        .unwrap();
        let cloud = read_scan(&src_log.scans[i].path).unwrap().cloud;
        write_scan(&dst.join(format!("lidar/{i}.{ext}")), &cloud, *fmt).unwrap();
        scan_ts.push_str(&format!("{}\n", src_log.scans[i].timestamp_ns));
    }
    std::fs::write(dst.join("scans.csv"), scan_ts).unwrap();
    std::fs::copy(src.join("CAM.csv"), dst.join("frames.csv")).unwrap();
    // Keep only the first four frame timestamps.
    let cam = std::fs::read_to_string(dst.join("frames.csv")).unwrap();
    std::fs::write(
        dst.join("frames.csv"),
        cam.lines().take(5).collect::<Vec<_>>().join("\n"),
    )
    .unwrap();
    std::fs::copy(src.join("calibration.json"), dst.join("extrinsic.json")).unwrap();
    std::fs::write(
        dst.join("manifest.json"),
        r#"{"images":"frames","scans":"lidar","image_timestamps":"frames.csv","scan_timestamps":"scans.csv","calibration":"extrinsic.json"}"#,
    )
    .unwrap();
    let out = tmp.path().join("ingest");
    let (ingested, record) =
        ingest::run(&Compute::Cpu, &dst, &IngestParams::default(), &out).unwrap();
    assert_eq!(ingested.log.layout, "manifest");
    assert_eq!(ingested.pairing.pairs.len(), 4);
    assert!(ingested.scan_points.iter().all(|&n| n > 1000));
    assert!(record.warnings.is_empty(), "{:?}", record.warnings);
}

#[test]
fn bad_logs_are_clear_errors_or_counted_warnings() {
    let tmp = tempfile::tempdir().unwrap();
    let base = tmp.path().join("base");
    small_log(&base, 3);
    let copy = |name: &str| -> PathBuf {
        let d = tmp.path().join(name);
        let status = Command::new("cp")
            .arg("-r")
            .arg(&base)
            .arg(&d)
            .status()
            .unwrap();
        assert!(status.success());
        d
    };

    let missing = tmp.path().join("nope");
    assert!(ingest_err(&missing).contains("nope"));

    let d = copy("no_calib");
    std::fs::remove_file(d.join("calibration.json")).unwrap();
    let e = ingest_err(&d);
    assert!(e.contains("calibration") && e.contains("missing"), "{e}");

    let d = copy("bad_calib");
    let mut c: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("calibration.json")).unwrap()).unwrap();
    c["T_cam_lidar"] =
        serde_json::json!({"matrix_row_major": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]});
    std::fs::write(d.join("calibration.json"), c.to_string()).unwrap();
    let e = ingest_err(&d);
    assert!(e.contains("calibration.json") && e.contains("rigid"), "{e}");

    let d = copy("non_increasing");
    std::fs::write(
        d.join("CAM.csv"),
        "index,timestamp_ns\n0,100\n1,300\n2,200\n",
    )
    .unwrap();
    let e = ingest_err(&d);
    assert!(
        e.contains("CAM.csv") && e.contains("line 4") && e.contains("increase"),
        "{e}"
    );

    let d = copy("count_mismatch");
    std::fs::remove_file(d.join("pcd/000002.pcd")).unwrap();
    std::fs::remove_file(d.join("LIDAR.csv")).unwrap();
    let e = ingest_err(&d);
    assert!(e.contains("2 scans for 3 images"), "{e}");

    let d = copy("empty_sequence");
    for f in std::fs::read_dir(d.join("stitching")).unwrap() {
        std::fs::remove_file(f.unwrap().path()).unwrap();
    }
    let e = ingest_err(&d);
    assert!(e.contains("stitching") && e.contains("no files"), "{e}");

    let d = copy("truncated_scan");
    let p = d.join("pcd/000001.pcd");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 3]).unwrap();
    let e = ingest_err(&d);
    assert!(e.contains("000001.pcd"), "{e}");

    // NaN points and an empty scan: the run goes on with counted warnings.
    let d = copy("nan_and_empty");
    let mut cloud = read_scan(&d.join("pcd/000000.pcd")).unwrap().cloud;
    cloud.points[0] = [f32::NAN, 0.0, 0.0];
    cloud.points[1] = [1.0, f32::INFINITY, 0.0];
    write_scan(
        &d.join("pcd/000000.pcd"),
        &cloud,
        ScanFormat::Pcd(PcdEncoding::Binary),
    )
    .unwrap();
    let empty = omnisplat::io::pointcloud::PointCloud::default();
    write_scan(
        &d.join("pcd/000002.pcd"),
        &empty,
        ScanFormat::Pcd(PcdEncoding::Ascii),
    )
    .unwrap();
    let out = tmp.path().join("nan_out");
    let (ingested, rec) = ingest::run(&Compute::Cpu, &d, &IngestParams::default(), &out).unwrap();
    assert_eq!(rec.counts["dropped_non_finite_points"], 2);
    assert_eq!(rec.counts["empty_scans"], 1);
    assert_eq!(rec.warnings.len(), 3, "{:?}", rec.warnings);
    assert!(ingested.pairing.pairs.iter().all(|p| p.scan != 2));

    // Frames far from any scan are reported, not paired.
    let d = copy("far_times");
    std::fs::write(d.join("LIDAR.csv"), "0\n1000000000\n2000000000\n").unwrap();
    std::fs::write(d.join("CAM.csv"), "10000000\n1400000000\n2040000000\n").unwrap();
    let out = tmp.path().join("far_out");
    let (ingested, _) = ingest::run(&Compute::Cpu, &d, &IngestParams::default(), &out).unwrap();
    assert_eq!(ingested.pairing.unmatched_frames, vec![1]);
    assert_eq!(ingested.pairing.unused_scans, vec![1]);
}

#[test]
fn the_colorized_synthetic_map_matches_ground_truth_colours() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    let mut p = SynthParams {
        frames: 6,
        erp_width: 512,
        seed: 3,
        gt_samples_per_m2: 16.0,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 900;
    synth::run(&p, &log_dir).unwrap();
    let run_dir = tmp.path().join("run");
    let run = pipeline::run(&Compute::Cpu, &options(&log_dir, &run_dir)).unwrap();
    let colour = run.stages.iter().find(|s| s.stage == "colorize").unwrap();
    let count = |k: &str| colour.counts[k].as_f64().unwrap();
    eprintln!("{:?}", colour.counts);
    // colorize colours lidar-map's dense map, all of it.
    let lidar = run.stages.iter().find(|s| s.stage == "lidar-map").unwrap();
    assert_eq!(
        count("map_points"),
        lidar.counts["dense_map_points"].as_f64().unwrap()
    );
    // Measured on this short log (6 frames of 512 px, whose quarter-size
    // depth pixels are 2.8° wide): 68 % coloured, 75 % of the points within
    // 30 m of a frame, 76,668 points matched to ground truth, colour error
    // median 2 and mean 6.8 levels. The default log's 2048 px frames reach
    // over 90 % (README); the bounds here leave room either side.
    let near = count("colorized_fraction_within_30m");
    assert!(near > 0.6, "{:?}", colour.counts);
    assert!(near >= count("colorized_fraction"), "{:?}", colour.counts);
    assert_eq!(
        count("colorized_within_30m"),
        (near * count("points_within_30m")).round()
    );
    assert!(count("gt_matched_points") > 0.5 * count("colorized_points"));
    assert!(count("median_colour_error") < 4.0, "{:?}", colour.counts);
    assert!(count("mean_colour_error") < 12.0, "{:?}", colour.counts);
    let cloud = read_scan(&run_dir.join("colorize/coloured_map.ply"))
        .unwrap()
        .cloud;
    assert_eq!(cloud.len() as f64, count("colorized_points"));
    assert!(cloud.rgb.is_some());
}

#[test]
fn a_map_that_no_frame_sees_is_an_error_naming_the_calibration() {
    let tmp = tempfile::tempdir().unwrap();
    let log_dir = tmp.path().join("log");
    small_log(&log_dir, 1);
    let run_dir = tmp.path().join("run");
    pipeline::run(&Compute::Cpu, &options(&log_dir, &run_dir)).unwrap();
    // Replace the map by points inside the camera's minimum range: nothing is visible.
    let ingested = ingest::load(&run_dir.join("ingest")).unwrap();
    let camera = ingested
        .log
        .t_cam_lidar
        .inverse()
        .translation
        .as_vec3()
        .to_array();
    let cloud = omnisplat::io::pointcloud::PointCloud {
        points: vec![camera; 5],
        ..Default::default()
    };
    let map_dir = run_dir.join("lidar-map");
    write_scan(&map_dir.join("dense_map.ply"), &cloud, ScanFormat::Ply).unwrap();
    // The colorize stage of that run, written beside it.
    let stage = omnisplat::stages::colorize::ColorizeStage {
        options: Default::default(),
        gt_colours: None,
        ground_truth: None,
    };
    let out = tmp.path().join("c");
    let err = omnisplat::stages::run_stage(
        &omnisplat::stages::Context::new(&Compute::Cpu, &run_dir),
        &stage,
        &out,
        omnisplat::stages::Reuse::Never,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("calibration.json") && err.contains("T_cam_lidar"),
        "{err}"
    );
    assert!(
        !out.exists() && !tmp.path().join("c.partial").exists(),
        "a failed stage left an output folder"
    );
}

//! The run report (`omnisplat report`, and the one `run` writes): on a small
//! run every figure is drawn and every link resolves inside the report
//! folder; a missing stage and a corrupt `stage.json` are named while the
//! rest renders; text from the run is escaped; a folder that is not a run
//! is a clear error.
//!
//! The small run is real (ingest to prism on a 3-frame, 128 px synthetic
//! log, a second or two), with the later stages (sfm, align, train, a
//! sweep) written by the test as those stages lay their files out.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::{DQuat, DVec3};
use omnisplat::align::gate::{Alignment, Decision};
use omnisplat::artifacts::{StageRecord, FORMAT_VERSION};
use omnisplat::geometry::pose::Se3;
use omnisplat::geometry::similarity::Sim3;
use omnisplat::gpu::Compute;
use omnisplat::io::image::{save_png, PackedImage};
use omnisplat::kernels::erp_cubemap::Filter;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::report;
use omnisplat::stages::sfm::PoseRow;
use omnisplat::synth::{self, SynthParams};

const BIN: &str = env!("CARGO_BIN_EXE_omnisplat");

fn small_log(dir: &Path) {
    let mut p = SynthParams {
        frames: 3,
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
        ingest: Default::default(),
        face_size: Some(16),
        filter: Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: Some(log.join("gt/rig_scans.tum")),
        colorize: Default::default(),
        gt_colours: None,
        prism: Default::default(),
        keyframes: Default::default(),
        sfm: None,
        align: Default::default(),
        ground_truth_frames: None,
        train: None,
    }
}

/// A stage record as a stage writes it.
fn record(
    stage: &str,
    counts: serde_json::Value,
    warnings: &[&str],
    parameters: serde_json::Value,
) -> StageRecord {
    StageRecord {
        stage: stage.into(),
        format_version: FORMAT_VERSION.into(),
        fingerprint: "0".repeat(64),
        parameters,
        inputs: Vec::new(),
        upstream: Vec::new(),
        outputs: Vec::new(),
        counts: counts.as_object().cloned().unwrap_or_default(),
        seconds: 1.25,
        peak_device_bytes: 3 << 20,
        gpu_traffic: Default::default(),
        modelled_gpu_seconds: None,
        kernel_device_seconds: Default::default(),
        device: "test".into(),
        warnings: warnings.iter().map(|w| w.to_string()).collect(),
        failure: None,
    }
}

fn write_stage(run: &Path, r: &StageRecord) {
    let dir = run.join(&r.stage);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("stage.json"),
        serde_json::to_vec_pretty(r).unwrap(),
    )
    .unwrap();
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

/// `S_world_sfm` of the synthetic align stage.
fn world_from_sfm() -> Sim3 {
    Sim3 {
        scale: 2.5,
        rotation: DQuat::from_rotation_z(0.6),
        translation: DVec3::new(3.0, -1.0, 0.5),
    }
}

/// A tiny PNG of one colour.
fn png(path: &Path, rgb: [u8; 3]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    save_png(
        path,
        &PackedImage::from_fn(8, 6, |x, _| {
            [rgb[0], rgb[1], rgb[2].wrapping_add(x as u8), 255]
        }),
    )
    .unwrap();
}

/// The held-out view names of the synthetic train stage: one plain, one
/// with markup in its name.
const VIEWS: [&str; 2] = ["000000_F.png", "a&b<i>.png"];

/// The warning with markup that sfm records.
const SCRIPT_WARNING: &str = "keyframe 1 (<script>alert(1)</script>) not registered";

/// sfm, align, train and a sweep, as those stages lay out their files,
/// over the real run: every keyframe registered at the camera centre the
/// odometry gives, in an SfM frame `world_from_sfm()` away. Returns those
/// centres (world).
fn add_later_stages(run: &Path) -> Vec<DVec3> {
    let ingested = omnisplat::stages::ingest::load(&run.join("ingest")).unwrap();
    let keyframes = omnisplat::stages::keyframes::load(&run.join("keyframes")).unwrap();
    let trajectory =
        omnisplat::stages::lidar_map::read_trajectory(&run.join("lidar-map/trajectory.json"))
            .unwrap();
    let lidar_from_cam = ingested.log.t_cam_lidar.inverse();
    let sfm_from_world = world_from_sfm().inverse();
    let (mut poses, mut centres) = (Vec::new(), Vec::new());
    let mut faces =
        String::from("keyframe,frame,face,keypoints,observations,textured,registered\n");
    for (k, &f) in keyframes.iter().enumerate() {
        let frame = ingested.log.frames.iter().find(|x| x.index == f).unwrap();
        let world_cam = omnisplat::stages::colorize::cam_from_world(
            &trajectory,
            &lidar_from_cam,
            frame.timestamp_ns,
        )
        .inverse();
        centres.push(world_cam.translation);
        let sfm_from_rig = Se3::new(
            DQuat::from_rotation_y(0.3 * k as f64),
            sfm_from_world.transform_point(world_cam.translation),
        );
        poses.push(PoseRow {
            keyframe: k,
            frame: format!("{f:06}"),
            timestamp_ns: Some(frame.timestamp_ns),
            pose: sfm_from_rig.inverse(),
        });
        for (face, textured, registered) in [
            ("F", true, true),
            ("R", true, true),
            ("B", true, false),
            ("L", true, true),
            ("U", false, false),
            ("D", true, true),
        ] {
            faces.push_str(&format!(
                "{k},{f:06},{face},500,120,{textured},{registered}\n"
            ));
        }
    }
    let sfm = run.join("sfm");
    write(
        &sfm.join("poses.json"),
        &serde_json::to_string(&poses).unwrap(),
    );
    write(&sfm.join("faces.csv"), &faces);
    write_stage(
        run,
        &record(
            "sfm",
            serde_json::json!({"registered_keyframes": poses.len(), "sfm_rec_ratio": 0.6667}),
            &[SCRIPT_WARNING],
            serde_json::json!({}),
        ),
    );

    let align = run.join("align");
    let alignment = Alignment {
        world_from_sfm: world_from_sfm(),
        decision: Decision::Icp,
        lidar_reinforcement: true,
        reason: "ICP passed".into(),
    };
    write(
        &align.join("alignment.json"),
        &serde_json::to_string(&alignment).unwrap(),
    );
    write(
        &align.join("registration.csv"),
        "step,fitness,inlier_rmse_m,correspondences,correction_m,correction_deg,error\n\
         similarity,0.41,0.12,100,0,0,\n\
         global,,,,,,\"no matches, <none>\"\n\
         icp,0.83,0.04,400,0.1,0.5,\n",
    );
    write_stage(
        run,
        &record(
            "align",
            serde_json::json!({"decision": "icp", "gate_reason": "ICP fitness 0.83 >= 0.5", "scale": 2.5}),
            &["global registration failed: no matches, <none>"],
            serde_json::json!({"gate": {"min_fitness": 0.5, "max_rmse_m": 0.1, "max_trajectory_rmse_m": 0.5}}),
        ),
    );

    let train = run.join("train");
    write(
        &train.join("results.csv"),
        "variant,init_gaussians,iterations,test_psnr,test_ssim,delta_psnr,train_seconds,gaussians,peak_device_mb\n\
         vanilla,1000,50,18.5,0.61,+0.000,12.0,1100,40.0\n\
         ours_n10,5000,50,19.25,0.64,+0.750,14.5,5200,55.5\n",
    );
    for (variant, colour) in [("vanilla", [200, 30, 30]), ("ours_n10", [30, 200, 30])] {
        for v in VIEWS {
            png(&train.join(variant).join("test").join(v), colour);
            png(&train.join(variant).join("test/gt").join(v), [30, 30, 200]);
        }
    }
    write_stage(
        run,
        &record(
            "train",
            serde_json::json!({"vanilla_test_psnr": 18.5, "ours_n10_test_psnr": 19.25}),
            &[],
            serde_json::json!({}),
        ),
    );

    write_sweep(run, &[1, 5, 10, 30], false);
    centres
}

/// A sweep as `omnisplat sweep` lays it out: one train stage folder per
/// (variant, seed) under `sweep/<variant>/seed_<s>/` (with held-out renders
/// when `renders`), `sweep_runs.csv` (one row per training) and
/// `sweep.csv` (means per variant), columns in their own order.
fn write_sweep(run: &Path, ns: &[u32], renders: bool) {
    let sweep = run.join("sweep");
    let mut runs = String::from(
        "variant,n,seed,init_points,iterations,psnr,ssim,lpips,train_seconds,gaussians,model_mb,peak_device_mb\n",
    );
    let mut summary = String::from(
        "variant,n,seeds,psnr,ssim,lpips,train_seconds,model_mb,peak_device_mb,delta_psnr\n",
    );
    let mut variants: Vec<(String, Option<u32>)> =
        vec![("vanilla".into(), None), ("no-prism".into(), None)];
    variants.extend(ns.iter().map(|&n| (format!("ours_n{n}"), Some(n))));
    for (k, (variant, n)) in variants.iter().enumerate() {
        let n_field = n.map_or(String::new(), |n| n.to_string());
        let base = 18.5 + 0.1 * k as f64;
        for seed in 0..2u32 {
            let psnr = base + 0.05 * seed as f64;
            runs.push_str(&format!(
                "{variant},{n_field},{seed},1000,50,{psnr},0.6,0.4,12.5,1200,{},{}\n",
                1 + k,
                40 + 5 * k
            ));
            let dir = sweep.join(variant).join(format!("seed_{seed}"));
            write_stage(
                &sweep.join(variant),
                &record(
                    &format!("seed_{seed}"),
                    serde_json::json!({"test_psnr": psnr}),
                    &[],
                    serde_json::json!({}),
                ),
            );
            if renders {
                for v in VIEWS {
                    png(&dir.join("test").join(v), [10 * k as u8, 100, 100]);
                    png(&dir.join("test/gt").join(v), [30, 30, 200]);
                }
            }
        }
        summary.push_str(&format!(
            "{variant},{n_field},2,{},0.6,0.4,12.5,{},{},{:+.3}\n",
            base + 0.025,
            1 + k,
            40 + 5 * k,
            0.1 * k as f64
        ));
    }
    write(&sweep.join("sweep_runs.csv"), &runs);
    write(&sweep.join("sweep.csv"), &summary);
}

fn links(html: &str) -> Vec<String> {
    let mut out = Vec::new();
    for attr in ["src=\"", "href=\""] {
        let mut rest = html;
        while let Some(i) = rest.find(attr) {
            rest = &rest[i + attr.len()..];
            let end = rest.find('"').expect("a closed attribute");
            out.push(rest[..end].to_string());
            rest = &rest[end..];
        }
    }
    out
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&#39;", "'")
        .replace("&amp;", "&")
}

/// Every `src` and `href` of the page is an in-page anchor that exists, or a
/// relative path to a file inside the page's folder. Returns the files.
fn assert_no_broken_link(index: &Path) -> Vec<String> {
    let html = std::fs::read_to_string(index).unwrap();
    let dir = index.parent().unwrap().canonicalize().unwrap();
    let mut files = Vec::new();
    for link in links(&html) {
        let link = unescape(&link);
        if let Some(id) = link.strip_prefix('#') {
            assert!(
                html.contains(&format!("id=\"{id}\"")),
                "anchor #{id} has no target"
            );
            continue;
        }
        assert!(
            !link.contains(':') && !link.starts_with('/') && !link.split('/').any(|c| c == ".."),
            "link {link} is not a plain relative path"
        );
        let target = dir
            .join(&link)
            .canonicalize()
            .unwrap_or_else(|e| panic!("broken link {link}: {e}"));
        assert!(
            target.starts_with(&dir) && target.is_file(),
            "link {link} leaves the report folder or is not a file"
        );
        files.push(link);
    }
    files
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn a_small_run_gets_every_figure_and_no_broken_link() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    small_log(&log);
    let run = tmp.path().join("run");
    pipeline::run(&Compute::Cpu, &options(&log, &run)).unwrap();
    let centres = add_later_stages(&run);

    let r = report::write(&Compute::Cpu, &run, None).unwrap();
    assert_eq!(r.index, run.join("report/index.html"));
    assert!(r.problems.is_empty(), "{:?}", r.problems);
    assert!(r.not_drawn.is_empty(), "{:?}", r.not_drawn);
    let dir = run.join("report");
    for f in report::FIGURES {
        assert!(r.figures.iter().any(|g| g == f), "{f} not drawn");
        let bytes = read(&dir.join(f));
        if f.ends_with(".svg") {
            let svg = String::from_utf8(bytes).unwrap();
            assert!(
                svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
                "{f}"
            );
            // Something is plotted, not just the axes.
            assert!(
                svg.contains("<polyline") || svg.matches("<rect").count() > 3,
                "{f} has no data"
            );
        }
    }
    // Two views, each rendered by vanilla and ours_n10, and their ground truth.
    let renders: Vec<&String> = r
        .figures
        .iter()
        .filter(|f| f.starts_with("renders/"))
        .collect();
    assert_eq!(renders.len(), 2 * 3, "{renders:?}");

    // The overlay: the frame's size, both panels; the map's colours sit on
    // the pixels they came from, far better than on a frame turned 90°.
    let o = r.overlay.as_ref().unwrap();
    let overlay = image::open(dir.join("overlay.png")).unwrap();
    assert_eq!((overlay.width(), overlay.height()), (128, 3 * 64));
    assert_eq!((o.width, o.height), (128, 3 * 64));
    assert!(o.visible_points > 100 && o.drawn_points > 0, "{o:?}");
    assert!(
        o.colour_difference < 0.5 * o.colour_difference_turned,
        "the points do not match their frame: {o:?}"
    );

    let html = std::fs::read_to_string(&r.index).unwrap();
    let linked = assert_no_broken_link(&r.index);
    for f in &r.figures {
        assert!(linked.contains(f), "{f} is written but not on the page");
    }
    // The stage table has every stage, the gate decision is there, and
    // the run's text is escaped.
    for stage in [
        "ingest",
        "lidar-map",
        "keyframes",
        "cubemap",
        "sfm",
        "align",
        "colorize",
        "prism",
        "train",
        "sweep/ours_n30/seed_1",
        "sweep/vanilla/seed_0",
    ] {
        assert!(
            html.contains(&format!("<td>{stage}</td>")),
            "{stage} not in the table"
        );
    }
    assert!(html.contains("<b>align</b>: icp — ICP fitness 0.83 &gt;= 0.5"));
    assert!(!html.to_lowercase().contains("<script"));
    assert!(html.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
    assert!(html.contains("a&amp;b&lt;i&gt;.png") && !html.contains("<i>"));

    // The tracks: SfM centres land on the cameras they were made from;
    // the ground truth starts where the odometry does.
    let placed = report::tracks::sfm_centres_in_world(&run).unwrap();
    assert_eq!(placed.len(), centres.len());
    for (a, b) in placed.iter().zip(&centres) {
        assert!((*a - *b).length() < 1e-6, "{a} vs {b}");
    }
    let lidar_map: StageRecord =
        serde_json::from_slice(&read(&run.join("lidar-map/stage.json"))).unwrap();
    let lidar =
        omnisplat::stages::lidar_map::read_trajectory(&run.join("lidar-map/trajectory.json"))
            .unwrap();
    let (truth_file, truth) = report::tracks::truth_in_world(&lidar_map, &lidar)
        .unwrap()
        .expect("the run was given ground truth");
    assert!(truth_file.ends_with("gt/rig_scans.tum"));
    assert!((truth[0] - lidar[0].1.translation).length() < 1e-9);
    let far = lidar
        .iter()
        .map(|(_, p)| {
            truth
                .iter()
                .map(|q| (*q - p.translation).length())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max);
    assert!(far < 0.5, "the odometry is {far} m from the placed truth");

    // The CLI writes the same report elsewhere with --out: same bytes,
    // figures beside the page.
    let other = tmp.path().join("elsewhere/page.html");
    let out = Command::new(BIN)
        .args(["--device", "cpu", "report"])
        .arg(&run)
        .arg("--out")
        .arg(&other)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(read(&other), read(&r.index), "the page differs run to run");
    for f in &r.figures {
        assert_eq!(
            read(&other.with_file_name(f)),
            read(&dir.join(f)),
            "{f} differs run to run"
        );
    }
    assert_no_broken_link(&other);
}

#[test]
fn a_missing_stage_and_a_corrupt_stage_json_are_named_and_the_rest_renders() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    small_log(&log);
    let run = tmp.path().join("run");
    // `run` writes the report at its end.
    let out = Command::new(BIN)
        .args([
            "--device",
            "cpu",
            "run",
            "--no-sfm",
            "--face-size",
            "16",
            "--log",
        ])
        .arg(&log)
        .arg("--out")
        .arg(&run)
        .arg("--ground-truth")
        .arg(log.join("gt/rig_scans.tum"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = run.join("report");
    for f in ["index.html", "trajectory.svg", "prism.svg", "overlay.png"] {
        assert!(dir.join(f).is_file(), "run wrote no report/{f}");
    }
    assert_no_broken_link(&dir.join("index.html"));

    std::fs::remove_dir_all(run.join("keyframes")).unwrap();
    std::fs::write(run.join("prism/stage.json"), "{ not json").unwrap();
    let out = Command::new(BIN)
        .args(["--device", "cpu", "report"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("stage keyframes is missing"), "{stdout}");

    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(
        html.contains("stage keyframes is missing"),
        "the missing stage is not named"
    );
    assert!(
        html.contains("prism/stage.json is corrupt: not a stage record"),
        "the corrupt stage.json is not named"
    );
    assert!(html.contains("The overlay check not drawn: stage keyframes is missing"));
    assert!(html.contains("The PRISM chart not drawn"));
    // The rest still renders; what cannot be drawn any more is gone, not stale.
    let linked = assert_no_broken_link(&dir.join("index.html"));
    assert!(linked.iter().any(|l| l == "trajectory.svg"), "{linked:?}");
    assert!(!dir.join("prism.svg").exists() && !dir.join("overlay.png").exists());
    assert!(!linked
        .iter()
        .any(|l| l == "prism.svg" || l == "overlay.png"));
}

#[test]
fn text_from_the_run_is_escaped() {
    // A run folder of two stage records only: no run.json, the rest missing.
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    write_stage(
        &run,
        &record(
            "ingest",
            serde_json::json!({"frames": 2, "note": "<b>bold</b>"}),
            &["frame <script>alert('x')</script>.png & \"more\""],
            serde_json::json!({}),
        ),
    );
    let mut failed = record(
        "lidar-map",
        serde_json::json!({}),
        &[],
        serde_json::json!({}),
    );
    failed.failure = Some("<img src=x onerror=alert(1)>".into());
    write_stage(&run, &failed);

    let r = report::write(&Compute::Cpu, &run, None).unwrap();
    let html = std::fs::read_to_string(&r.index).unwrap();
    let lower = html.to_lowercase();
    assert!(
        !lower.contains("<script") && !lower.contains("<img src=x") && !html.contains("<b>bold")
    );
    assert!(html.contains(
        "frame &lt;script&gt;alert(&#39;x&#39;)&lt;/script&gt;.png &amp; &quot;more&quot;"
    ));
    assert!(html.contains("&lt;img src=x onerror=alert(1)&gt;"));
    assert!(html.contains("stage lidar-map failed"));
    assert!(html.contains("no run.json"));
    for stage in ["keyframes", "cubemap", "colorize", "prism"] {
        assert!(
            html.contains(&format!("stage {stage} is missing")),
            "{stage}"
        );
    }
    assert!(r.figures.is_empty(), "{:?}", r.figures);
    assert_no_broken_link(&r.index);
}

#[test]
fn a_sweep_without_a_train_stage_gives_the_charts_and_the_render_grid() {
    // What `demo` leaves: no train stage, the trainings under sweep/.
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    write_sweep(&run, &[5, 10], true);
    let r = report::write(&Compute::Cpu, &run, None).unwrap();
    for f in [
        "psnr.svg",
        "ssim.svg",
        "lpips.svg",
        "train_seconds.svg",
        "peak_memory.svg",
        "model_size.svg",
    ] {
        assert!(
            r.figures.iter().any(|g| g == f),
            "{f} not drawn: {:?}",
            r.not_drawn
        );
    }
    // The grid: vanilla, ours(n) by n, then no-prism, from each variant's seed 0.
    let html = std::fs::read_to_string(&r.index).unwrap();
    let header = "<th>view</th><th>vanilla</th><th>ours_n5</th><th>ours_n10</th><th>no-prism</th><th>ground truth</th>";
    assert!(html.contains(header), "no render grid in column order");
    let renders: Vec<&String> = r
        .figures
        .iter()
        .filter(|f| f.starts_with("renders/"))
        .collect();
    assert_eq!(renders.len(), 2 * 5, "{renders:?}");
    assert!(html.contains("<td>sweep/ours_n10/seed_1</td>"));
    // The PSNR chart's vanilla line is the mean of vanilla's two seeds.
    let psnr = std::fs::read_to_string(run.join("report/psnr.svg")).unwrap();
    assert!(psnr.contains("vanilla (SfM points only): 18.525"), "{psnr}");
    assert_no_broken_link(&r.index);
}

#[test]
fn a_folder_that_is_not_a_run_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let nowhere: PathBuf = tmp.path().join("no-such-run");
    let out = Command::new(BIN)
        .args(["--device", "cpu", "report"])
        .arg(&nowhere)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(&nowhere.display().to_string()) && stderr.contains("no such run folder"),
        "{stderr}"
    );
    assert!(
        !nowhere.exists(),
        "a report was written for a run that is not there"
    );

    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = report::write(&Compute::Cpu, &empty, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a run folder"), "{e}");
    assert!(!empty.join("report").exists());
}

//! The one shape of a stage, seen from outside the crate as a new stage
//! (align, fuse, train, ...) would be written: a `Stage` run through
//! `run_stage` is reused exactly when its parameters, inputs and upstream
//! fingerprints are unchanged and its outputs intact; a recorded failure is
//! published and repeated; bad input publishes nothing. And the pipeline's
//! list of stages is in an order where every stage's upstream comes first.

use std::path::{Path, PathBuf};

use omnisplat::artifacts::{StageRecord, StageWriter};
use omnisplat::gpu::Compute;
use omnisplat::stages::{run_stage, Context, Reuse, Stage, Status};
use omnisplat::{Error, Result};

/// Reads a number from a file outside the run, writes it to `value.txt`.
struct Source {
    file: PathBuf,
}

impl Stage for Source {
    fn name(&self) -> &'static str {
        "source"
    }

    fn parameters(&self) -> serde_json::Value {
        serde_json::json!({})
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(vec![self.file.clone()])
    }

    fn run(&self, _ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let text = std::fs::read_to_string(&self.file).map_err(|e| Error::io(&self.file, e))?;
        let v: i64 = text
            .trim()
            .parse()
            .map_err(|_| Error::bad_file(&self.file, "not a number"))?;
        writer.write("value.txt", v.to_string().as_bytes())?;
        writer.count("value", v);
        Ok(())
    }
}

/// Reads `source/value.txt` of the run and writes it times `factor`; a
/// factor of 0 is a recorded failure (valid input, no result).
struct Scale {
    factor: i64,
}

impl Stage for Scale {
    fn name(&self) -> &'static str {
        "scale"
    }

    fn parameters(&self) -> serde_json::Value {
        serde_json::json!({ "factor": self.factor })
    }

    fn upstream(&self) -> Vec<&'static str> {
        vec!["source"]
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let path = ctx.stage_dir("source").join("value.txt");
        let v: i64 = std::fs::read_to_string(&path)
            .map_err(|e| Error::io(&path, e))?
            .parse()
            .map_err(|_| Error::bad_file(&path, "not a number"))?;
        if self.factor == 0 {
            writer.count("scaled", 0);
            writer.fail("a factor of 0 scales nothing");
            return Ok(());
        }
        writer.write_csv(
            "scaled.csv",
            &["value", "scaled"],
            [vec![v.to_string(), (v * self.factor).to_string()]],
        )?;
        Ok(())
    }
}

fn record(dir: &Path) -> StageRecord {
    serde_json::from_slice(&std::fs::read(dir.join("stage.json")).unwrap()).unwrap()
}

#[test]
fn a_stage_is_reused_exactly_when_nothing_it_depends_on_changed() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("n.txt");
    std::fs::write(&file, "7").unwrap();
    let run = tmp.path().join("run");
    let ctx = Context::new(&Compute::Cpu, &run);
    let source = Source { file: file.clone() };
    let go = |stage: &dyn Stage, reuse: Reuse| {
        run_stage(&ctx, stage, &ctx.stage_dir(stage.name()), reuse)
            .unwrap()
            .status
    };
    let both = |factor: i64| {
        [
            go(&source, Reuse::IfUpToDate),
            go(&Scale { factor }, Reuse::IfUpToDate),
        ]
    };
    assert_eq!(both(3), [Status::Ran, Status::Ran]);
    assert_eq!(
        std::fs::read_to_string(run.join("scale/scaled.csv")).unwrap(),
        "value,scaled\n7,21\n"
    );
    assert_eq!(both(3), [Status::UpToDate, Status::UpToDate]);

    // What stage.json records is what the stage declared.
    let r = record(&run.join("scale"));
    assert_eq!(r.parameters, serde_json::json!({ "factor": 3 }));
    let src = record(&run.join("source"));
    assert_eq!(r.upstream, vec![("source".to_string(), src.fingerprint)]);
    let canonical = std::fs::canonicalize(&file).unwrap();
    assert_eq!(src.inputs[0].path, canonical.display().to_string());

    // A parameter: that stage only.
    assert_eq!(both(4), [Status::UpToDate, Status::Ran]);
    // An input: that stage, and the one downstream through its fingerprint.
    std::fs::write(&file, "8").unwrap();
    assert_eq!(both(4), [Status::Ran, Status::Ran]);
    assert_eq!(
        std::fs::read_to_string(run.join("scale/scaled.csv")).unwrap(),
        "value,scaled\n8,32\n"
    );
    // A damaged output: that stage.
    std::fs::write(run.join("scale/scaled.csv"), "garbage").unwrap();
    assert_eq!(both(4), [Status::UpToDate, Status::Ran]);
    // Reuse::Never runs an up-to-date stage anyway.
    assert_eq!(go(&source, Reuse::Never), Status::Ran);
}

#[test]
fn a_recorded_failure_is_published_and_repeated_when_reused() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("n.txt");
    std::fs::write(&file, "5").unwrap();
    let run = tmp.path().join("run");
    let ctx = Context::new(&Compute::Cpu, &run);
    run_stage(
        &ctx,
        &Source { file },
        &run.join("source"),
        Reuse::IfUpToDate,
    )
    .unwrap();
    let scale = Scale { factor: 0 };
    let dir = run.join("scale");
    let err = run_stage(&ctx, &scale, &dir, Reuse::IfUpToDate)
        .unwrap_err()
        .to_string();
    assert!(err.contains("scale: a factor of 0"), "{err}");
    assert!(!err.contains("up to date"), "{err}");
    let r = record(&dir);
    assert_eq!(r.failure.as_deref(), Some("a factor of 0 scales nothing"));
    assert_eq!(r.counts["scaled"], 0);
    let again = run_stage(&ctx, &scale, &dir, Reuse::IfUpToDate)
        .unwrap_err()
        .to_string();
    assert!(
        again.contains("up to date")
            && again.contains("a factor of 0")
            && again.contains("stage.json"),
        "{again}"
    );
}

#[test]
fn bad_input_and_a_missing_upstream_publish_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let ctx = Context::new(&Compute::Cpu, &run);
    // The upstream stage has not run: an error naming it and where it was looked for.
    let err = run_stage(&ctx, &Scale { factor: 2 }, &run.join("scale"), Reuse::Never)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("source") && err.contains("stage.json") && err.contains("has not run"),
        "{err}"
    );
    // Bad input: the error names the file, and no folder is left.
    let file = tmp.path().join("n.txt");
    std::fs::write(&file, "seven").unwrap();
    let err = run_stage(&ctx, &Source { file }, &run.join("source"), Reuse::Never)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("n.txt") && err.contains("not a number"),
        "{err}"
    );
    assert!(!run.join("source").exists() && !run.join("source.partial").exists());
    assert!(!run.join("scale").exists() && !run.join("scale.partial").exists());
}

/// Every upstream stage a stage of `run` names comes before it in the list,
/// with and without SfM, so a stage added to the list reads only what the
/// ones before it wrote.
#[test]
fn the_pipeline_lists_every_stage_after_its_upstream() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("log");
    let mut p = omnisplat::synth::SynthParams {
        frames: 1,
        erp_width: 64,
        ..Default::default()
    };
    p.lidar.azimuth_steps = 90;
    omnisplat::synth::run(&p, &log).unwrap();
    let options = |sfm: bool, method, train: bool| omnisplat::pipeline::RunOptions {
        log: log.clone(),
        out: tmp.path().join("run"),
        ingest: Default::default(),
        face_size: None,
        filter: omnisplat::kernels::erp_cubemap::Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: None,
        colorize: Default::default(),
        gt_colours: None,
        prism: Default::default(),
        keyframes: omnisplat::stages::keyframes::KeyframeParams {
            method,
            ..Default::default()
        },
        sfm: sfm.then(Default::default),
        align: Default::default(),
        ground_truth_frames: None,
        train: train.then(omnisplat::stages::train::TrainStageParams::quick),
    };
    use omnisplat::stages::keyframes::KeyframeMethod;
    for (sfm, method, train) in [
        (true, KeyframeMethod::Overlap, false),
        (true, KeyframeMethod::Overlap, true),
        (false, KeyframeMethod::Motion, false),
        // Training reads fuse's datasets: without SfM there are none.
        (false, KeyframeMethod::Motion, true),
    ] {
        let stages = omnisplat::pipeline::stages(&options(sfm, method, train)).unwrap();
        let names: Vec<&str> = stages.iter().map(|s| s.name()).collect();
        let mut want = vec!["ingest", "lidar-map", "keyframes", "cubemap"];
        if sfm {
            want.extend(["sfm", "align"]);
        }
        want.extend(["colorize", "prism"]);
        // Fusion needs the SfM model and its alignment.
        if sfm {
            want.push("fuse");
            if train {
                want.push("train");
            }
        }
        assert_eq!(names, want);
        for (i, s) in stages.iter().enumerate() {
            for up in s.upstream() {
                assert!(
                    names[..i].contains(&up),
                    "{} reads {up}, which does not run before it",
                    s.name()
                );
            }
        }
    }
}

//! Pipeline stages, one module each, all of one shape: a [`Stage`] names
//! itself, its parameters, the upstream stages and outside files it reads,
//! and writes its outputs through a [`StageWriter`]. [`run_stage`] does what
//! every caller (a subcommand, `run`, `demo`, a test) does around a stage:
//! fingerprint, reuse when up to date, otherwise run into `<stage>.partial/`
//! and commit atomically.

pub mod align;
pub mod colorize;
pub mod cubemap;
pub mod demo;
pub mod fuse;
pub mod ingest;
pub mod keyframes;
pub mod lidar_map;
pub mod prism;
pub mod sfm;
pub mod sweep;
pub mod train;

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use crate::artifacts::{
    digest_file, fingerprint, up_to_date, FileDigest, StageRecord, StageWriter,
};
use crate::error::{Error, Result};
use crate::gpu::Compute;

/// What a stage runs with: the device and the run folder whose stage
/// folders (`<run>/<name>`) hold its upstream artifacts.
#[derive(Clone, Copy)]
pub struct Context<'a> {
    pub compute: &'a Compute,
    pub run: &'a Path,
}

impl<'a> Context<'a> {
    pub fn new(compute: &'a Compute, run: &'a Path) -> Self {
        Context { compute, run }
    }

    /// For a stage written into a folder of its own (`--out DIR`), which
    /// reads no upstream stage: the run is that folder's parent.
    pub fn beside(compute: &'a Compute, out: &'a Path) -> Self {
        let run = out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        Context { compute, run }
    }

    /// The folder of stage `name` in this run.
    pub fn stage_dir(&self, name: &str) -> PathBuf {
        self.run.join(name)
    }

    /// `ingest/log.json` of this run.
    pub fn ingested(&self) -> Result<ingest::IngestedLog> {
        ingest::load(&self.stage_dir("ingest"))
    }

    /// The fingerprint stage `name` recorded in this run: what a stage
    /// downstream of it folds into its own, so it reruns when that changes.
    pub fn fingerprint_of(&self, name: &str) -> Result<String> {
        let path = self.stage_dir(name).join("stage.json");
        let bytes = std::fs::read(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::bad_file(
                &path,
                format!(
                    "the {name} stage has not run in {} (`omnisplat run` runs every stage)",
                    self.run.display()
                ),
            ),
            _ => Error::io(&path, e),
        })?;
        let record: StageRecord = serde_json::from_slice(&bytes)
            .map_err(|e| Error::bad_file(&path, format!("not a stage record: {e}")))?;
        Ok(record.fingerprint)
    }
}

/// One pipeline stage. Everything that decides its outputs is in
/// [`Stage::parameters`], [`Stage::inputs`] (by digest) and the
/// fingerprints of [`Stage::upstream`], so a stage whose three are unchanged
/// is reused instead of run.
pub trait Stage {
    /// The stage's name: its folder in a run and `stage` in `stage.json`.
    fn name(&self) -> &'static str;

    /// The parameters as `stage.json` records them (and the fingerprint hashes them).
    fn parameters(&self) -> serde_json::Value;

    /// The stages of the run folder whose artifacts this one reads.
    fn upstream(&self) -> Vec<&'static str> {
        Vec::new()
    }

    /// Files read from outside the run's upstream stage folders (log files,
    /// ground truth, a cloud given by path), digested into `stage.json`.
    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(Vec::new())
    }

    /// Do the work: every output goes through `writer`, which the caller commits.
    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()>;
}

/// Whether [`run_stage`] may reuse a stage folder that is up to date.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reuse {
    /// Skip the stage when its record has this fingerprint and intact outputs.
    IfUpToDate,
    /// Run it anyway (the library's one-stage conveniences, which tests
    /// call to compare two runs).
    Never,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Status {
    #[serde(rename = "ran")]
    Ran,
    #[serde(rename = "up to date")]
    UpToDate,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ran => "ran",
            Status::UpToDate => "up to date",
        }
    }
}

/// What [`run_stage`] did.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub record: StageRecord,
    pub status: Status,
    /// Wall time of the call, the fingerprint and reuse check included.
    pub seconds: f64,
}

/// What a stage's fingerprint is made of: its parameters, its inputs
/// digested, its upstream fingerprints read from the run.
type Identity = (serde_json::Value, Vec<FileDigest>, Vec<(String, String)>);

fn identity(ctx: &Context, stage: &dyn Stage) -> Result<Identity> {
    let inputs = stage
        .inputs(ctx)?
        .par_iter()
        .map(|p| digest_file(p))
        .collect::<Result<Vec<_>>>()?;
    let upstream = stage
        .upstream()
        .into_iter()
        .map(|name| Ok((name.to_string(), ctx.fingerprint_of(name)?)))
        .collect::<Result<Vec<_>>>()?;
    Ok((stage.parameters(), inputs, upstream))
}

/// Run `stage` into the stage folder `dir` (in a run: `ctx.stage_dir(name)`),
/// or reuse it when `reuse` allows and it is up to date. A stage that
/// records a failure, fresh or reused, is an error after its folder is
/// published; a stage that fails on the device is left as
/// `<stage>.partial/error.txt`.
pub fn run_stage(ctx: &Context, stage: &dyn Stage, dir: &Path, reuse: Reuse) -> Result<Outcome> {
    let name = stage.name();
    if let Some(g) = ctx.compute.gpu() {
        g.reset_peak_memory();
    }
    let t = Instant::now();
    let (parameters, inputs, upstream) = identity(ctx, stage)?;
    if reuse == Reuse::IfUpToDate {
        let fp = fingerprint(name, &parameters, &inputs, &upstream);
        if let Some(record) = up_to_date(dir, &fp) {
            if let Some(e) = record.failure_error(dir, true) {
                return Err(e);
            }
            return Ok(Outcome {
                record,
                status: Status::UpToDate,
                seconds: t.elapsed().as_secs_f64(),
            });
        }
    }
    let mut writer = StageWriter::begin(dir, name, parameters, inputs, upstream)?;
    if let Err(e) = stage.run(ctx, &mut writer) {
        // The writer removes its partial folder when dropped; a device
        // failure then leaves a fresh one holding only error.txt.
        drop(writer);
        return Err(device_failure(dir, e.in_stage(name)));
    }
    let record = writer.commit(ctx.compute)?;
    Ok(Outcome {
        record,
        status: Status::Ran,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// A stage that failed on the device (out of memory, lost, over a limit)
/// is left as `<stage>.partial/` holding only `error.txt`: nothing of it is
/// published, the folder says what happened, and the next run replaces it.
/// Bad input, by contrast, leaves nothing behind (the error names the file).
fn device_failure(dir: &Path, e: Error) -> Error {
    if matches!(
        e,
        Error::OutOfMemory(_) | Error::DeviceLost(_) | Error::OverLimit { .. } | Error::Gpu { .. }
    ) {
        let partial = dir.with_file_name(format!(
            "{}.partial",
            dir.file_name().unwrap_or_default().to_string_lossy()
        ));
        if std::fs::create_dir_all(&partial).is_ok() {
            let _ = std::fs::write(partial.join("error.txt"), format!("{e}\n"));
        }
    }
    e
}

/// The parameters of a stage as JSON (they are plain data: serialising cannot fail).
pub(crate) fn json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("parameters serialise")
}

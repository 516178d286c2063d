//! The artifact contract: a run folder with one sub-folder per stage.
//!
//! A stage writes into `<stage>.partial/` through a [`StageWriter`] and
//! commits by swapping that folder into place, so a stage folder is always
//! either the complete previous result or the complete new one: a run killed
//! mid-stage leaves only a `.partial` folder, which the next attempt deletes.
//! Each stage folder holds its outputs, CSV tables of its per-item rows, and
//! `stage.json` ([`StageRecord`]): parameters, digests of inputs and
//! outputs, counts, timings, peak device bytes, device, warnings.
//!
//! A stage is up to date when its `stage.json` has the same fingerprint (a
//! digest of the stage name, the code version, the parameters and the input
//! digests) and every recorded output is still there with its digest.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::gpu::{Compute, CostModel, KernelTime, Traffic};
use crate::io::atomic::{ensure_writable_dir, write_atomic};

/// Bump when a stage's outputs change meaning, so old runs are recomputed.
/// (artifacts3: a stage that fails on valid input says so in `failure`,
/// which a reused record must repeat.)
pub const FORMAT_VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "+artifacts3");

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq)]
pub struct FileDigest {
    /// Relative to the stage folder for outputs; absolute (canonical) for
    /// inputs, so a run folder means the same from any current directory.
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRecord {
    pub stage: String,
    pub format_version: String,
    pub fingerprint: String,
    pub parameters: serde_json::Value,
    pub inputs: Vec<FileDigest>,
    /// Fingerprints of the stages this one read from.
    pub upstream: Vec<(String, String)>,
    pub outputs: Vec<FileDigest>,
    pub counts: serde_json::Map<String, serde_json::Value>,
    pub seconds: f64,
    pub peak_device_bytes: u64,
    /// What the stage asked of the device: submissions, host waits, bytes
    /// each way, dispatches (all zero on the CPU path).
    #[serde(default)]
    pub gpu_traffic: Traffic,
    /// `gpu_traffic` priced by the RTX 4080 cost model: an estimate, not a
    /// measurement (see `omnisplat info --cost-model`).
    #[serde(default)]
    pub modelled_gpu_seconds: Option<f64>,
    /// Device seconds per kernel, measured with timestamp queries when the
    /// run was profiled (`OMNISPLAT_PROFILE=1` on an adapter with
    /// TIMESTAMP_QUERY); empty otherwise.
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub kernel_device_seconds: std::collections::BTreeMap<String, KernelTime>,
    pub device: String,
    pub warnings: Vec<String>,
    /// Why the stage could not produce its result on valid input (e.g. SfM
    /// with no pair to initialise from). The record is published so the
    /// failure is not recomputed, but committing it, or reusing it, is an
    /// error that repeats this reason.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub failure: Option<String>,
}

impl StageRecord {
    /// The error a recorded failure stands for (None for a stage that succeeded).
    pub fn failure_error(&self, stage_dir: &Path, reused: bool) -> Option<Error> {
        self.failure.as_ref().map(|why| {
            Error::Stage(format!(
                "{}{}: {why} (recorded in {})",
                self.stage,
                if reused {
                    " (up to date, unchanged input)"
                } else {
                    ""
                },
                stage_dir.join("stage.json").display()
            ))
        })
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of a file, streamed, under its canonical path: a stage's record
/// of its inputs (and its fingerprint) must not depend on the directory the
/// command was started from. ([`StageWriter::commit`] names outputs relative
/// to the stage folder instead.)
pub fn digest_file(path: &Path) -> Result<FileDigest> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let path = &std::fs::canonicalize(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(FileDigest {
        path: path.to_string_lossy().into_owned(),
        bytes,
        sha256: hex(&hasher.finalize()),
    })
}

pub fn fingerprint(
    stage: &str,
    parameters: &serde_json::Value,
    inputs: &[FileDigest],
    upstream: &[(String, String)],
) -> String {
    let mut h = Sha256::new();
    h.update(stage.as_bytes());
    h.update([0]);
    h.update(FORMAT_VERSION.as_bytes());
    h.update([0]);
    h.update(serde_json::to_vec(parameters).expect("parameters serialise"));
    for d in inputs {
        h.update([0]);
        h.update(d.path.as_bytes());
        h.update(d.sha256.as_bytes());
    }
    for (name, fp) in upstream {
        h.update([1]);
        h.update(name.as_bytes());
        h.update(fp.as_bytes());
    }
    hex(&h.finalize())
}

/// A CSV table in memory: RFC 4180 quoting where a field needs it (a comma,
/// a quote or a line break, as in a path or a failure reason), `\n` line
/// ends, every row as wide as the header.
pub fn csv_table(
    header: &[&str],
    rows: impl IntoIterator<Item = Vec<String>>,
) -> std::result::Result<Vec<u8>, String> {
    let mut w = csv::WriterBuilder::new()
        .terminator(csv::Terminator::Any(b'\n'))
        .from_writer(Vec::new());
    w.write_record(header).map_err(|e| e.to_string())?;
    for row in rows {
        w.write_record(&row).map_err(|e| e.to_string())?;
    }
    w.into_inner().map_err(|e| e.to_string())
}

/// The record of a stage folder, if it is complete and matches `fingerprint`.
pub fn up_to_date(stage_dir: &Path, fingerprint: &str) -> Option<StageRecord> {
    let bytes = std::fs::read(stage_dir.join("stage.json")).ok()?;
    let record: StageRecord = serde_json::from_slice(&bytes).ok()?;
    if record.fingerprint != fingerprint {
        return None;
    }
    for out in &record.outputs {
        let d = digest_file(&stage_dir.join(&out.path)).ok()?;
        if d.bytes != out.bytes || d.sha256 != out.sha256 {
            return None;
        }
    }
    Some(record)
}

/// Writes one stage's folder; see the module docs.
pub struct StageWriter {
    final_dir: PathBuf,
    work_dir: PathBuf,
    record: StageRecord,
    output_names: Vec<String>,
    started: Instant,
    fault_after: Option<usize>,
    committed: bool,
}

impl Drop for StageWriter {
    /// A stage that fails (returns an error) leaves no `.partial` folder behind.
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.work_dir);
        }
    }
}

impl StageWriter {
    pub fn begin(
        final_dir: &Path,
        stage: &str,
        parameters: serde_json::Value,
        inputs: Vec<FileDigest>,
        upstream: Vec<(String, String)>,
    ) -> Result<StageWriter> {
        let name = final_dir
            .file_name()
            .ok_or_else(|| {
                Error::InvalidArgument(format!("{} is not a folder name", final_dir.display()))
            })?
            .to_string_lossy()
            .into_owned();
        let parent = final_dir.parent().unwrap_or(Path::new("."));
        ensure_writable_dir(if parent.as_os_str().is_empty() {
            Path::new(".")
        } else {
            parent
        })?;
        let work_dir = final_dir.with_file_name(format!("{name}.partial"));
        if work_dir.exists() {
            std::fs::remove_dir_all(&work_dir).map_err(|e| Error::io(&work_dir, e))?;
        }
        std::fs::create_dir_all(&work_dir).map_err(|e| Error::io(&work_dir, e))?;
        let fp = fingerprint(stage, &parameters, &inputs, &upstream);
        let fault_after = std::env::var("OMNISPLAT_FAULT").ok().and_then(|v| {
            let (s, n) = v.split_once(':')?;
            (s == stage).then(|| n.parse().ok()).flatten()
        });
        Ok(StageWriter {
            final_dir: final_dir.to_path_buf(),
            work_dir,
            record: StageRecord {
                stage: stage.to_string(),
                format_version: FORMAT_VERSION.to_string(),
                fingerprint: fp,
                parameters,
                inputs,
                upstream,
                outputs: Vec::new(),
                counts: serde_json::Map::new(),
                seconds: 0.0,
                peak_device_bytes: 0,
                gpu_traffic: Traffic::default(),
                modelled_gpu_seconds: None,
                kernel_device_seconds: Default::default(),
                device: String::new(),
                warnings: Vec::new(),
                failure: None,
            },
            output_names: Vec::new(),
            started: Instant::now(),
            fault_after,
            committed: false,
        })
    }

    /// The folder outputs go to until [`StageWriter::commit`].
    pub fn dir(&self) -> &Path {
        &self.work_dir
    }

    pub fn fingerprint(&self) -> &str {
        &self.record.fingerprint
    }

    /// Note an output that was written (atomically) into [`StageWriter::dir`].
    /// `OMNISPLAT_FAULT=<stage>:<n>` aborts the process after the n-th output,
    /// which is how the tests simulate a run killed mid-stage.
    pub fn record_output(&mut self, name: &str) {
        self.output_names.push(name.to_string());
        if self.fault_after == Some(self.output_names.len()) {
            eprintln!(
                "OMNISPLAT_FAULT: aborting {} after {} outputs",
                self.record.stage,
                self.output_names.len()
            );
            std::process::abort();
        }
    }

    pub fn write(&mut self, name: &str, bytes: &[u8]) -> Result<()> {
        write_atomic(&self.work_dir.join(name), bytes)?;
        self.record_output(name);
        Ok(())
    }

    /// A CSV table: `header` then one line per row (fields already formatted).
    pub fn write_csv(
        &mut self,
        name: &str,
        header: &[&str],
        rows: impl IntoIterator<Item = Vec<String>>,
    ) -> Result<()> {
        // A row of the wrong width is a bug in the stage, not bad input.
        let bytes = csv_table(header, rows)
            .map_err(|e| Error::Stage(format!("{}: {e}", self.work_dir.join(name).display())))?;
        self.write(name, &bytes)
    }

    pub fn count(&mut self, key: &str, value: impl Into<serde_json::Value>) {
        self.record.counts.insert(key.to_string(), value.into());
    }

    /// Record that the stage cannot produce its result from this (valid)
    /// input: [`StageWriter::commit`] still publishes the folder with its
    /// counts and warnings, then returns the failure as an error.
    pub fn fail(&mut self, reason: impl Into<String>) {
        self.record.failure = Some(reason.into());
    }

    pub fn warn(&mut self, message: impl Into<String>) {
        let m = message.into();
        tracing::warn!(stage = %self.record.stage, "{m}");
        self.record.warnings.push(m);
    }

    /// Digest the outputs, write `stage.json`, and swap the folder into place.
    /// A stage that recorded a [`StageWriter::fail`]ure is published, then
    /// reported as an error.
    pub fn commit(mut self, compute: &Compute) -> Result<StageRecord> {
        let mut outputs = Vec::with_capacity(self.output_names.len());
        for name in &self.output_names {
            let mut d = digest_file(&self.work_dir.join(name))?;
            d.path = name.clone();
            outputs.push(d);
        }
        outputs.sort_by(|a, b| a.path.cmp(&b.path));
        outputs.dedup_by(|a, b| a.path == b.path);
        self.record.outputs = outputs;
        self.record.seconds = self.started.elapsed().as_secs_f64();
        self.record.peak_device_bytes = compute.peak_device_bytes();
        if let Some(g) = compute.gpu() {
            let traffic = g.traffic_since_mark();
            self.record.gpu_traffic = traffic;
            self.record.modelled_gpu_seconds =
                Some(CostModel::RTX_4080.estimate(&traffic).total_seconds);
            self.record.kernel_device_seconds = g.kernel_times();
            // The stage is over: its idle buffers go back to the device.
            g.trim_pool();
        }
        self.record.device = compute.device_name();
        let json = serde_json::to_vec_pretty(&self.record).expect("record serialises");
        write_atomic(&self.work_dir.join("stage.json"), &json)?;

        let old = self.final_dir.with_file_name(format!(
            "{}.old",
            self.final_dir
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
        ));
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        }
        if self.final_dir.exists() {
            std::fs::rename(&self.final_dir, &old).map_err(|e| Error::io(&self.final_dir, e))?;
        }
        std::fs::rename(&self.work_dir, &self.final_dir)
            .map_err(|e| Error::io(&self.final_dir, e))?;
        self.committed = true;
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        }
        match self.record.failure_error(&self.final_dir, false) {
            Some(e) => Err(e),
            None => Ok(self.record.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_back(bytes: &[u8]) -> Vec<Vec<String>> {
        csv::ReaderBuilder::new()
            .has_headers(false)
            .from_reader(bytes)
            .records()
            .map(|r| r.unwrap().iter().map(str::to_string).collect())
            .collect()
    }

    #[test]
    fn csv_fields_with_commas_quotes_and_newlines_round_trip() {
        let awkward = vec![
            "/logs/run 3, left/000001.png".to_string(),
            "he said \"no\"".to_string(),
            "two\nlines".to_string(),
        ];
        let bytes = csv_table(&["path", "reason", "note"], [awkward.clone()]).unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(
            text.contains("\"/logs/run 3, left/000001.png\"")
                && text.contains("\"he said \"\"no\"\"\""),
            "{text}"
        );
        assert_eq!(
            read_back(&bytes),
            vec![
                vec!["path".to_string(), "reason".into(), "note".into()],
                awkward
            ]
        );
    }

    #[test]
    fn plain_csv_fields_are_written_as_before() {
        // Tables of numbers and simple names keep the bytes of a plain comma join.
        let bytes = csv_table(
            &["frame", "keyframe", "", "overlap"],
            [vec!["0".into(), "true".into(), "".into(), "0.2500".into()]],
        )
        .unwrap();
        assert_eq!(bytes, b"frame,keyframe,,overlap\n0,true,,0.2500\n");
    }

    #[test]
    fn a_csv_row_of_the_wrong_width_is_refused() {
        let e = csv_table(&["a", "b"], [vec!["1".into()]]).unwrap_err();
        assert!(e.contains("fields"), "{e}");
    }
}

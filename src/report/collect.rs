//! What a run folder holds, stage by stage: each stage's `stage.json` read
//! into a typed record, or the reason it cannot be (missing, corrupt, failed
//! on valid input, failed on the device). The report's table and every
//! figure start from this, so one bad stage costs its own rows and figures,
//! never the page.

use std::path::{Path, PathBuf};

use crate::artifacts::StageRecord;
use crate::error::{Error, Result};

/// The stages of `omnisplat run`, in the order [`crate::pipeline::stages`]
/// runs them. A run folder without `run.json` (a run that stopped, or stages
/// run one by one) is expected to hold these.
pub const PIPELINE_STAGES: &[&str] = &[
    "ingest",
    "lidar-map",
    "keyframes",
    "cubemap",
    "sfm",
    "align",
    "colorize",
    "prism",
    "fuse",
    "train",
];

/// What became of one stage of the run.
#[derive(Debug, Clone)]
pub enum StageState {
    /// `stage.json` read; `status` is what `run.json` says of it ("ran",
    /// "up to date") when it lists the stage.
    Done {
        record: Box<StageRecord>,
        status: Option<String>,
    },
    /// The stage ran on valid input and recorded why it produced no result.
    Failed {
        record: Box<StageRecord>,
        reason: String,
    },
    /// The last attempt failed on the device: `<stage>.partial/error.txt`.
    DeviceFailure { error: String },
    /// The folder is there but its `stage.json` cannot be used.
    Corrupt { path: PathBuf, problem: String },
    /// The run should have it (it is in `run.json`, or the run has no
    /// `run.json` and the stage is one of `omnisplat run`'s) and it is not there.
    Missing,
}

#[derive(Debug, Clone)]
pub struct StageEntry {
    pub name: String,
    pub dir: PathBuf,
    pub state: StageState,
}

impl StageEntry {
    /// The record of a stage that produced one (done or failed).
    pub fn record(&self) -> Option<&StageRecord> {
        match &self.state {
            StageState::Done { record, .. } | StageState::Failed { record, .. } => Some(record),
            _ => None,
        }
    }

    /// One word for the table.
    pub fn status(&self) -> String {
        match &self.state {
            StageState::Done { status, .. } => status.clone().unwrap_or_else(|| "done".into()),
            StageState::Failed { .. } => "failed".into(),
            StageState::DeviceFailure { .. } => "device failure".into(),
            StageState::Corrupt { .. } => "corrupt".into(),
            StageState::Missing => "missing".into(),
        }
    }

    /// What is wrong with the stage, in words; None for a stage that is done.
    pub fn problem(&self) -> Option<String> {
        match &self.state {
            StageState::Done { .. } => None,
            StageState::Failed { reason, .. } => {
                Some(format!("stage {} failed: {reason}", self.name))
            }
            StageState::DeviceFailure { error } => {
                Some(format!("stage {} failed on the device: {error}", self.name))
            }
            StageState::Corrupt { path, problem } => Some(format!(
                "stage {}: {} is corrupt: {problem}",
                self.name,
                path.display()
            )),
            StageState::Missing => Some(format!(
                "stage {} is missing: no {} folder",
                self.name,
                self.dir.display()
            )),
        }
    }
}

/// The run folder, read.
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub dir: PathBuf,
    /// From `run.json`, when the run finished and wrote one.
    pub device: Option<String>,
    pub seconds: Option<f64>,
    /// Why `run.json` was not used (absent or corrupt); None when it was.
    pub run_json_note: Option<String>,
    pub stages: Vec<StageEntry>,
}

impl RunInfo {
    pub fn stage(&self, name: &str) -> Option<&StageEntry> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// The record of a stage that is done (not failed, missing or corrupt).
    pub fn done(&self, name: &str) -> Option<&StageRecord> {
        match &self.stage(name)?.state {
            StageState::Done { record, .. } => Some(record),
            _ => None,
        }
    }

    /// Ok when every stage named is done, else why not (what a figure
    /// that needs them says instead of being drawn).
    pub fn need(&self, names: &[&str]) -> std::result::Result<(), String> {
        let problems: Vec<String> = names
            .iter()
            .filter(|n| self.done(n).is_none())
            .map(|n| match self.stage(n) {
                Some(s) => s.problem().unwrap_or_default(),
                None => format!("the run has no {n} stage"),
            })
            .collect();
        if problems.is_empty() {
            Ok(())
        } else {
            Err(problems.join("; "))
        }
    }

    /// The stages that are not done, with why.
    pub fn problems(&self) -> Vec<String> {
        self.stages.iter().filter_map(|s| s.problem()).collect()
    }
}

/// The stage names and statuses `run.json` lists, its device and seconds.
struct RunJson {
    stages: Vec<(String, Option<String>)>,
    device: Option<String>,
    seconds: Option<f64>,
}

fn read_run_json(path: &Path) -> std::result::Result<RunJson, String> {
    let bytes = std::fs::read(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            "no run.json (the run did not finish, or its stages were run one by one): \
             the stages of `omnisplat run` are expected"
                .to_string()
        } else {
            format!("{}: {e}", path.display())
        }
    })?;
    let v: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| format!("{} is corrupt ({e}): ignored", path.display()))?;
    let stages = v["stages"]
        .as_array()
        .ok_or_else(|| format!("{} lists no stages: ignored", path.display()))?
        .iter()
        .filter_map(|s| {
            Some((
                s["stage"].as_str()?.to_string(),
                s["status"].as_str().map(str::to_string),
            ))
        })
        .collect();
    Ok(RunJson {
        stages,
        device: v["device"].as_str().map(str::to_string),
        seconds: v["seconds"].as_f64(),
    })
}

fn read_stage(dir: &Path, status: Option<String>) -> StageState {
    if let Ok(error) = std::fs::read_to_string(partial_dir(dir).join("error.txt")) {
        return StageState::DeviceFailure {
            error: error.trim().to_string(),
        };
    }
    if !dir.is_dir() {
        return StageState::Missing;
    }
    let path = dir.join("stage.json");
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return StageState::Corrupt {
                path,
                problem: "the stage folder has no stage.json".into(),
            }
        }
        Err(e) => {
            return StageState::Corrupt {
                path,
                problem: e.to_string(),
            }
        }
    };
    match serde_json::from_slice::<StageRecord>(&bytes) {
        Ok(record) => match record.failure.clone() {
            Some(reason) => StageState::Failed {
                record: Box::new(record),
                reason,
            },
            None => StageState::Done {
                record: Box::new(record),
                status,
            },
        },
        Err(e) => StageState::Corrupt {
            path,
            problem: format!("not a stage record: {e}"),
        },
    }
}

fn partial_dir(dir: &Path) -> PathBuf {
    let name = dir.file_name().unwrap_or_default().to_string_lossy();
    dir.with_file_name(format!("{name}.partial"))
}

/// Folders that hold a stage (a `stage.json`, or a `.partial` folder with
/// `error.txt`), by stage name relative to the run: the run's own, and
/// those one or two levels down in a folder that is no stage itself (the
/// sweep's `sweep/<variant>/seed_<s>`). A stage folder is not looked into.
fn stage_folders(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    scan(dir, "", 0, &mut names)?;
    Ok(names)
}

fn scan(dir: &Path, prefix: &str, depth: usize, names: &mut Vec<String>) -> Result<()> {
    let mut entries: Vec<(String, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let path = entry.path();
        if path.is_dir() {
            entries.push((entry.file_name().to_string_lossy().into_owned(), path));
        }
    }
    entries.sort();
    for (name, path) in entries {
        if let Some(stage) = name.strip_suffix(".partial") {
            if path.join("error.txt").is_file() {
                names.push(format!("{prefix}{stage}"));
            }
        } else if path.join("stage.json").is_file() {
            names.push(format!("{prefix}{name}"));
        } else if depth < 2 && !(depth == 0 && name == "report") {
            scan(&path, &format!("{prefix}{name}/"), depth + 1, names)?;
        }
    }
    Ok(())
}

/// Read the run folder `dir`: a clear error when it does not exist or holds
/// no stage at all; otherwise every stage, whatever its state.
pub fn read_run(dir: &Path) -> Result<RunInfo> {
    let meta = std::fs::metadata(dir).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::bad_file(dir, "no such run folder"),
        _ => Error::io(dir, e),
    })?;
    if !meta.is_dir() {
        return Err(Error::bad_file(dir, "not a run folder (a file)"));
    }
    let run_json = read_run_json(&dir.join("run.json"));
    let on_disk = stage_folders(dir)?;
    if run_json.is_err() && on_disk.is_empty() {
        return Err(Error::bad_file(
            dir,
            "not a run folder: no run.json and no stage folder with a stage.json",
        ));
    }
    let (listed, device, seconds, note) = match run_json {
        Ok(r) => (r.stages, r.device, r.seconds, None),
        Err(note) => (
            PIPELINE_STAGES
                .iter()
                .map(|s| (s.to_string(), None))
                .collect(),
            None,
            None,
            Some(note),
        ),
    };
    let mut names: Vec<(String, Option<String>)> = listed;
    for n in on_disk {
        if !names.iter().any(|(m, _)| *m == n) {
            names.push((n, None));
        }
    }
    // The pipeline's order, then the others (a sweep, a stage run by hand) by name.
    let rank = |n: &str| {
        PIPELINE_STAGES
            .iter()
            .position(|s| *s == n)
            .unwrap_or(PIPELINE_STAGES.len())
    };
    names.sort_by(|a, b| (rank(&a.0), &a.0).cmp(&(rank(&b.0), &b.0)));
    let stages = names
        .into_iter()
        .map(|(name, status)| {
            let stage_dir = dir.join(&name);
            StageEntry {
                state: read_stage(&stage_dir, status),
                dir: stage_dir,
                name,
            }
        })
        .collect();
    Ok(RunInfo {
        dir: dir.to_path_buf(),
        device,
        seconds,
        run_json_note: note,
        stages,
    })
}

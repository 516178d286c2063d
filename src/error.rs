//! One error type for the library. Every fallible public function returns
//! [`Result`]; the CLI turns these into a message and a non-zero exit.

use std::path::PathBuf;

/// Errors that omnisplat reports to its caller. None of them is a panic.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No wgpu adapter could be opened (no Vulkan/Metal/DX12 driver, or none with compute).
    #[error("no GPU adapter available ({0}); install a Vulkan driver (Debian: mesa-vulkan-drivers) or run with --device cpu")]
    NoAdapter(String),

    /// The device ran out of memory while allocating or running a kernel.
    #[error("device out of memory: {0}")]
    OutOfMemory(String),

    /// The device was lost (driver reset, removal, or a fatal kernel fault).
    #[error("GPU device lost: {0}")]
    DeviceLost(String),

    /// A buffer or dispatch would exceed a device limit.
    #[error("{what} needs {requested} but the device allows at most {limit} ({limit_name})")]
    OverLimit {
        what: String,
        requested: u64,
        limit: u64,
        limit_name: &'static str,
    },

    /// wgpu reported a validation or internal error (a bug in a kernel or its host code).
    #[error("GPU error in {context}: {message}")]
    Gpu { context: String, message: String },

    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// A file exists but its content is not what the stage expects.
    #[error("{}: {problem}", path.display())]
    BadFile { path: PathBuf, problem: String },

    /// A parameter is out of range or inconsistent.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),

    /// A stage ran on valid input but could not produce its result (e.g.
    /// SfM with no pair to initialise from); its `stage.json` says why.
    #[error("{0}")]
    Stage(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// Name the stage a device error happened in (out of memory, lost
    /// device, over a limit, a wgpu error); other errors already name their
    /// file or parameter and pass through.
    pub fn in_stage(self, stage: &str) -> Self {
        match self {
            Error::OutOfMemory(m) => Error::OutOfMemory(format!("stage {stage}: {m}")),
            Error::DeviceLost(m) => Error::DeviceLost(format!("stage {stage}: {m}")),
            Error::OverLimit {
                what,
                requested,
                limit,
                limit_name,
            } => Error::OverLimit {
                what: format!("stage {stage}: {what}"),
                requested,
                limit,
                limit_name,
            },
            Error::Gpu { context, message } => Error::Gpu {
                context: format!("stage {stage}: {context}"),
                message,
            },
            other => other,
        }
    }

    pub fn bad_file(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Error::BadFile {
            path: path.into(),
            problem: problem.into(),
        }
    }
}

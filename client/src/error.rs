//! The error of running scans, sweeps and the reproduction (the library's; the binary wraps it
//! in `anyhow` for its messages).

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::feedforward::FeedforwardError;
use crate::scan::ScanError;
use crate::surface::SurfaceError;

/// Why a run failed (not an abort of the ESC: that is a result, in the report).
#[derive(Debug, Error)]
pub enum RunError {
    /// Reading or writing a file or directory.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A directory could not be created.
    #[error("cannot create the directory {}: {source}", path.display())]
    CreateDir {
        /// The directory.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A JSON file that does not parse (the message names the field).
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The error.
        source: serde_json::Error,
    },
    /// Encoding JSON.
    #[error("encoding JSON: {0}")]
    Encode(#[from] serde_json::Error),
    /// A surface could not be built.
    #[error(transparent)]
    Surface(#[from] SurfaceError),
    /// A scan failed.
    #[error(transparent)]
    Scan(#[from] ScanError),
    /// A feedforward source could not be built.
    #[error(transparent)]
    Feedforward(#[from] FeedforwardError),
    /// The learner could not be reached.
    #[error(transparent)]
    Learner(#[from] sqdm_learner_client::ClientError),
    /// The in-process learner did not start.
    #[error("starting the learner: {0}")]
    Serve(#[from] sqdm_learner::server::ServeError),
    /// A scan's task panicked or was cancelled.
    #[error("a scan task failed: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// A setting that cannot be run (the message names it).
    #[error("{0}")]
    Config(String),
    /// A named scan of a sweep failed.
    #[error("{name}: {source}")]
    Named {
        /// The scan.
        name: String,
        /// Why.
        source: Box<RunError>,
    },
}

impl RunError {
    /// An I/O error at `path`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
        move |source| RunError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// This error as the failure of the scan `name`.
    pub fn in_scan(self, name: &str) -> RunError {
        RunError::Named {
            name: name.to_string(),
            source: Box::new(self),
        }
    }
}

/// Reads and parses the JSON file at `path`.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, RunError> {
    let text = std::fs::read_to_string(path).map_err(|source| RunError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| RunError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `v` as pretty JSON to `path`.
pub fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<(), RunError> {
    std::fs::write(path, serde_json::to_vec_pretty(v)?).map_err(RunError::io(path))
}

/// Creates `dir` and its parents.
pub fn create_dir(dir: &Path) -> Result<(), RunError> {
    std::fs::create_dir_all(dir).map_err(|source| RunError::CreateDir {
        path: dir.to_path_buf(),
        source,
    })
}

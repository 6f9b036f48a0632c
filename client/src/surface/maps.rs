//! The map files a surface may be given as (`--surface-file`), and what goes wrong reading
//! them; [`super::file`] reads them.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use sqdm_learner::gsf::GsfError;
use thiserror::Error;

/// What a map file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapKind {
    /// V+ per pixel, V.
    Plus,
    /// V- per pixel, V.
    Minus,
    /// The potential at the quantum dot, V.
    Potential,
}

/// What is wrong with a map file's contents or a `--surface-file` argument.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{0}")]
pub struct BadMap(pub String);

impl From<&str> for BadMap {
    fn from(s: &str) -> Self {
        Self(s.to_string())
    }
}

impl From<String> for BadMap {
    fn from(s: String) -> Self {
        Self(s)
    }
}

/// One map file of a surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapFile {
    /// What it holds.
    pub kind: MapKind,
    /// Where it is.
    pub path: PathBuf,
}

impl std::str::FromStr for MapFile {
    type Err = BadMap;

    /// `plus=PATH`, `minus=PATH`, `potential=PATH`, or a bare `PATH` (a V+ map).
    fn from_str(s: &str) -> Result<Self, BadMap> {
        let (kind, path) = match s.split_once('=') {
            Some(("plus", p)) => (MapKind::Plus, p),
            Some(("minus", p)) => (MapKind::Minus, p),
            Some(("potential", p)) => (MapKind::Potential, p),
            Some((k, _)) if !k.contains('/') && !k.contains('.') => {
                return Err(BadMap(format!(
                    "{k:?} is not a map kind: use plus=PATH, minus=PATH or potential=PATH"
                )));
            }
            _ => (MapKind::Plus, s),
        };
        if path.is_empty() {
            return Err("the map file path is empty".into());
        }
        Ok(Self {
            kind,
            path: PathBuf::from(path),
        })
    }
}

/// A surface file could not be used; every variant names the file and the problem.
#[derive(Debug, Error)]
pub enum SurfaceFileError {
    /// Reading the file failed.
    #[error("surface file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The GSF reader refused it.
    #[error("surface file {0}")]
    Gsf(#[from] GsfError),
    /// The contents are not a usable map.
    #[error("surface file {path}: {problem}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// The set of maps, or the config, does not describe a surface.
    #[error("surface files: {0}")]
    Config(String),
}

//! Persistence of sessions behind one small trait. The service commits a line to the store
//! before it acknowledges the line (the provisional prediction is the acknowledgement), saves the
//! config at creation and the latest hyperparameters (with FITC inducing inputs) after each fit,
//! and loads every session at start. [`MemoryStore`] is lost with the process; [`DiskStore`]
//! (redb, `--data-dir`) survives a crash. Its records are prost messages ([`record`]); files of
//! the first format are migrated when opened ([`legacy`]).

pub mod disk;
mod legacy;
mod record;
pub use disk::DiskStore;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

use thiserror::Error;

use crate::gp::types::Hyperparameters;
use crate::session::{ScanLine, SessionConfig};

/// A store operation failed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum StoreError {
    /// No session of that id is stored.
    #[error("store: no session {0}")]
    NoSession(String),
    /// The in-memory store's lock was poisoned by a panic.
    #[error("store: poisoned")]
    Poisoned,
    /// The store file could not be opened, read or written: which file, and why.
    #[error("store: {}: {message}", path.display())]
    File {
        /// The file (or data directory).
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

/// What a model save records besides the hyperparameters, so a restored session carries on
/// where it stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ModelState {
    /// The session's model version at the save.
    pub version: u64,
    /// The active-set line the learned point set (FITC inducing inputs) was placed for.
    pub points_anchor: Option<u32>,
}

/// What the store keeps of one session.
#[derive(Clone)]
pub struct StoredSession {
    /// The session id.
    pub id: String,
    /// The secret (a disk store should keep it readable by the server's user only).
    pub token: String,
    /// The config with every default filled in.
    pub config: SessionConfig,
    /// Lines in commit order (a rescan appears again; the last one wins).
    pub lines: Vec<ScanLine>,
    /// The latest fitted hyperparameters, if any.
    pub hyperparameters: Option<Hyperparameters>,
    /// At least the highest model version the session had (the saved one plus one per line
    /// committed since: each line builds at most one model), so versions stay monotonic.
    pub model_version: u64,
    /// [`ModelState::points_anchor`] of the saved model.
    pub points_anchor: Option<u32>,
}

// Manual: the token must never reach a log.
impl std::fmt::Debug for StoredSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoredSession")
            .field("id", &self.id)
            .field("token", &"<redacted>")
            .field("config", &self.config)
            .field("lines", &self.lines.len())
            .field("hyperparameters", &self.hyperparameters)
            .field("model_version", &self.model_version)
            .finish()
    }
}

/// Where sessions persist. Every method is synchronous and short: the service calls them from
/// blocking threads, never while holding the registry lock.
pub trait Store: Send + Sync + std::fmt::Debug + 'static {
    /// Records a new session.
    fn create(&self, id: &str, token: &str, config: &SessionConfig) -> Result<(), StoreError>;
    /// Durably appends a line; when it returns `Ok` the line survives a crash.
    fn commit_line(&self, id: &str, line: &ScanLine) -> Result<(), StoreError>;
    /// Replaces the session's latest hyperparameters (and inducing inputs), with the model
    /// version and point anchor they belong to.
    fn save_model(
        &self,
        id: &str,
        hyp: &Hyperparameters,
        state: ModelState,
    ) -> Result<(), StoreError>;
    /// Forgets a session.
    fn remove(&self, id: &str) -> Result<(), StoreError>;
    /// Every stored session, for the server's start.
    fn load_all(&self) -> Result<Vec<StoredSession>, StoreError>;
}

/// Sessions in memory: lost with the process.
#[derive(Debug, Default)]
pub struct MemoryStore {
    sessions: Mutex<HashMap<String, Entry>>,
}

/// A session in memory, and the lines it held at the last model save.
#[derive(Debug, Clone)]
struct Entry {
    session: StoredSession,
    lines_at_save: usize,
}

impl MemoryStore {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    fn with<T>(&self, id: &str, f: impl FnOnce(&mut Entry) -> T) -> Result<T, StoreError> {
        let mut map = self.sessions.lock().map_err(|_| StoreError::Poisoned)?;
        map.get_mut(id)
            .map(f)
            .ok_or_else(|| StoreError::NoSession(id.to_string()))
    }
}

impl Store for MemoryStore {
    fn create(&self, id: &str, token: &str, config: &SessionConfig) -> Result<(), StoreError> {
        let mut map = self.sessions.lock().map_err(|_| StoreError::Poisoned)?;
        let session = StoredSession {
            id: id.to_string(),
            token: token.to_string(),
            config: config.clone(),
            lines: Vec::new(),
            hyperparameters: None,
            model_version: 0,
            points_anchor: None,
        };
        map.insert(
            id.to_string(),
            Entry {
                session,
                lines_at_save: 0,
            },
        );
        Ok(())
    }

    fn commit_line(&self, id: &str, line: &ScanLine) -> Result<(), StoreError> {
        self.with(id, |e| e.session.lines.push(line.clone()))
    }

    fn save_model(
        &self,
        id: &str,
        hyp: &Hyperparameters,
        state: ModelState,
    ) -> Result<(), StoreError> {
        self.with(id, |e| {
            e.session.hyperparameters = Some(hyp.clone());
            e.session.model_version = state.version;
            e.session.points_anchor = state.points_anchor;
            e.lines_at_save = e.session.lines.len();
        })
    }

    fn remove(&self, id: &str) -> Result<(), StoreError> {
        let mut map = self.sessions.lock().map_err(|_| StoreError::Poisoned)?;
        map.remove(id);
        Ok(())
    }

    fn load_all(&self) -> Result<Vec<StoredSession>, StoreError> {
        let map = self.sessions.lock().map_err(|_| StoreError::Poisoned)?;
        // As the disk store reports it: each line committed since the save built at most one
        // model; before any save, one per line.
        Ok(map
            .values()
            .map(|e| {
                let mut s = e.session.clone();
                s.model_version += (s.lines.len() - e.lines_at_save) as u64;
                s
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn memory_store_keeps_lines_in_commit_order() {
        let s = MemoryStore::new();
        s.create("a", "t", &SessionConfig::default()).unwrap();
        let line = |k| ScanLine {
            index: k,
            values: vec![k as f64],
            valid: vec![true],
            budget: Duration::from_secs(1),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        };
        s.commit_line("a", &line(0)).unwrap();
        s.commit_line("a", &line(1)).unwrap();
        s.commit_line("a", &line(0)).unwrap();
        assert!(s.commit_line("b", &line(0)).is_err());
        let all = s.load_all().unwrap();
        assert_eq!(all.len(), 1);
        let idx: Vec<u32> = all[0].lines.iter().map(|l| l.index).collect();
        assert_eq!(idx, vec![0, 1, 0]);
        s.remove("a").unwrap();
        assert!(s.load_all().unwrap().is_empty());
    }

    /// The memory store keeps what the disk store keeps of a model (one `save_model` for both).
    #[test]
    fn memory_store_keeps_the_model_state_like_the_disk_store() {
        let s = MemoryStore::new();
        s.create("a", "t", &SessionConfig::default()).unwrap();
        let line = |k| ScanLine {
            index: k,
            values: vec![1.0],
            valid: vec![true],
            budget: Duration::from_secs(1),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        };
        s.commit_line("a", &line(0)).unwrap();
        s.commit_line("a", &line(1)).unwrap();
        assert_eq!(s.load_all().unwrap()[0].model_version, 2);
        let h = Hyperparameters {
            log_ell: vec![0.5],
            log_sf: 0.0,
            log_sn: -2.0,
            mean: 0.1,
            points: None,
        };
        let state = ModelState {
            version: 7,
            points_anchor: Some(1),
        };
        s.save_model("a", &h, state).unwrap();
        s.commit_line("a", &line(2)).unwrap();
        let a = &s.load_all().unwrap()[0];
        assert_eq!(a.hyperparameters.as_ref(), Some(&h));
        // Saved at 7; one line since.
        assert_eq!((a.model_version, a.points_anchor), (8, Some(1)));
        assert!(matches!(
            s.save_model("b", &h, state),
            Err(StoreError::NoSession(_))
        ));
    }
}

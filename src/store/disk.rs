//! The on-disk [`Store`]: one redb database file (`<data dir>/sessions.redb`).
//!
//! redb (pure Rust, copy-on-write B-trees, checksummed pages) commits each write transaction with
//! `Durability::Immediate`, i.e. fsync'd before `commit` returns: a line whose `commit_line`
//! returned `Ok` survives a SIGKILL or a power cut, and a crash mid-commit leaves the previous
//! state (redb recovers at the next open). One transaction per line costs one fsync
//! (milliseconds on an SSD; a scan line arrives every few seconds).
//!
//! Tables: `meta` (the format tag, so a foreign redb file is refused), `sessions` (id -> token +
//! config), `lines` ((id, seq) -> line, seq counts commits so rescans keep their order), `models`
//! (id -> latest hyperparameters + model version + inducing-input anchor). Values are the prost
//! messages of [`super::record`]: exact for every f64. A file of the first format
//! (`sqdm-learner-store/1`, a fixed little-endian encoding) is migrated when opened, in one
//! durable transaction: a crash during the migration leaves the old file as it was.
//!
//! The file holds session tokens, so it is created mode 0600 in a directory created 0700.

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use prost::Message;
use redb::{Database, ReadableTable, ReadableTableMetadata, TableDefinition};

use super::legacy::{self, FORMAT_V1};
use super::record::{LineRecord, ModelRecord, SessionRecord, encode};
use super::{ModelState, Store, StoreError, StoredSession};
use crate::gp::types::Hyperparameters;
use crate::proto;
use crate::session::{ScanLine, SessionConfig};

const META: TableDefinition<&str, &str> = TableDefinition::new("meta");
const SESSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("sessions");
const LINES: TableDefinition<(&str, u64), &[u8]> = TableDefinition::new("lines");
const MODELS: TableDefinition<&str, &[u8]> = TableDefinition::new("models");

/// The value of `meta["format"]`; bump when the encoding changes (and migrate the old one).
const FORMAT: &str = "sqdm-learner-store/2";

/// The store's file name inside the data directory.
pub const FILE_NAME: &str = "sessions.redb";

/// The page cache the store keeps in memory by default, bytes (`--store-cache-mib`). redb's own
/// default is 1 GiB, which a long-running server fills as the file grows: the store is written
/// once per line and read only at start-up, so a small cache costs little and keeps the server's
/// memory within what the session budgets account for.
pub const DEFAULT_CACHE_BYTES: usize = 32 << 20;

/// Sessions in a redb file.
pub struct DiskStore {
    db: Database,
    path: PathBuf,
}

impl std::fmt::Debug for DiskStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DiskStore")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

fn err(path: &Path, what: impl std::fmt::Display) -> StoreError {
    StoreError::File {
        path: path.to_path_buf(),
        message: what.to_string(),
    }
}

impl DiskStore {
    /// Opens (or creates) the store in `dir`. A file that is not an sqdm-learner store (garbage,
    /// another format, another program's redb database) is an error naming the file; so is a
    /// store another process holds open. The page cache is [`DEFAULT_CACHE_BYTES`].
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        Self::open_with_cache(dir, DEFAULT_CACHE_BYTES)
    }

    /// [`DiskStore::open`] with a page cache of `cache_bytes` (redb splits it nine to one
    /// between reads and writes).
    pub fn open_with_cache(dir: &Path, cache_bytes: usize) -> Result<Self, StoreError> {
        if dir.exists() && !dir.is_dir() {
            return Err(err(
                dir,
                format!(
                    "is a file, not a directory: the data dir holds the store file {FILE_NAME}; \
                     pass a directory"
                ),
            ));
        }
        create_private_dir(dir)
            .map_err(|e| err(dir, format!("cannot create the data dir: {e}")))?;
        let path = dir.join(FILE_NAME);
        let file = open_private_file(&path).map_err(|e| err(&path, e))?;
        let nonempty = file.metadata().map_err(|e| err(&path, e))?.len() > 0;
        // redb reports a bad header as an error but asserts on some pages damaged deeper down
        // (seen: region.rs `left == right`): we refuse the file rather than crash. The panic
        // hook is silenced meanwhile (this runs at start, before other threads), so the
        // operator sees one error naming the file, not a backtrace.
        let hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let opened = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            redb::Builder::new()
                .set_cache_size(cache_bytes)
                .create_file(file)
        }));
        std::panic::set_hook(hook);
        let db = match opened {
            Ok(Ok(db)) => db,
            Ok(Err(redb::DatabaseError::DatabaseAlreadyOpen)) => {
                return Err(err(&path, "the store is already open in another process"));
            }
            Ok(Err(e)) => {
                return Err(err(
                    &path,
                    format!("not a readable sqdm-learner store (corrupt or another format): {e}"),
                ));
            }
            Err(p) => {
                let why = p
                    .downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| p.downcast_ref::<&str>().copied())
                    .unwrap_or("?");
                return Err(err(
                    &path,
                    format!(
                        "the store is corrupt (redb failed an internal check: {})",
                        why.replace('\n', " ")
                    ),
                ));
            }
        };
        let store = Self { db, path };
        store.check_format(nonempty)?;
        Ok(store)
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn e(&self, what: impl std::fmt::Display) -> StoreError {
        err(&self.path, what)
    }

    /// Tags a new store; refuses a redb file without (or with another) tag.
    fn check_format(&self, existed: bool) -> Result<(), StoreError> {
        let rtx = self.db.begin_read().map_err(|e| self.e(e))?;
        let tag = match rtx.open_table(META) {
            Ok(t) => t
                .get("format")
                .map_err(|e| self.e(e))?
                .map(|v| v.value().to_string()),
            Err(redb::TableError::TableDoesNotExist(_)) => None,
            Err(e) => return Err(self.e(format!("not an sqdm-learner store: {e}"))),
        };
        drop(rtx);
        match tag {
            Some(t) if t == FORMAT => Ok(()),
            Some(t) if t == FORMAT_V1 => self
                .write(migrate_v1)
                .map_err(|e| self.e(format!("migrating from {FORMAT_V1:?}: {e}"))),
            Some(t) => Err(self.e(format!(
                "store format {t:?}, this server reads {FORMAT:?} and {FORMAT_V1:?}"
            ))),
            None => {
                let has_tables = {
                    let rtx = self.db.begin_read().map_err(|e| self.e(e))?;
                    rtx.list_tables().map_err(|e| self.e(e))?.next().is_some()
                };
                if existed && has_tables {
                    return Err(
                        self.e("a redb database of another program (no sqdm-learner format tag)")
                    );
                }
                self.write(|w| {
                    w.open_table(META)?.insert("format", FORMAT)?;
                    w.open_table(SESSIONS)?;
                    w.open_table(LINES)?;
                    w.open_table(MODELS)?;
                    Ok(())
                })
            }
        }
    }

    /// One durable write transaction.
    fn write(
        &self,
        f: impl FnOnce(&redb::WriteTransaction) -> Result<(), Failure>,
    ) -> Result<(), StoreError> {
        let w = self.db.begin_write().map_err(|e| self.e(e))?;
        match f(&w) {
            Ok(()) => w.commit().map_err(|e| self.e(e)),
            Err(e) => {
                let _ = w.abort();
                Err(self.e(e))
            }
        }
    }
}

/// A failure inside a transaction: redb's or ours.
#[derive(Debug)]
struct Failure(String);

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

macro_rules! from_redb {
    ($($t:ty),*) => {$(
        impl From<$t> for Failure {
            fn from(e: $t) -> Self {
                Failure(e.to_string())
            }
        }
    )*};
}
from_redb!(redb::TableError, redb::StorageError, redb::Error);

#[cfg(unix)]
fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    if dir.is_dir() {
        return Ok(());
    }
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(dir)
}

#[cfg(not(unix))]
fn create_private_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)
}

fn open_private_file(path: &Path) -> std::io::Result<File> {
    let mut o = OpenOptions::new();
    o.read(true).write(true).create(true).truncate(false);
    #[cfg(unix)]
    {
        use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
        o.mode(0o600);
        let f = o.open(path)?;
        // An existing file keeps its mode on open: tighten it (it holds tokens).
        f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
        Ok(f)
    }
    #[cfg(not(unix))]
    o.open(path)
}

fn last_seq(
    lines: &impl ReadableTable<(&'static str, u64), &'static [u8]>,
    id: &str,
) -> Result<u64, Failure> {
    Ok(lines
        .range((id, 0)..=(id, u64::MAX))?
        .next_back()
        .transpose()?
        .map_or(0, |(k, _)| k.value().1))
}

/// Rewrites every record of a v1 store as a prost record and tags the file v2.
fn migrate_v1(w: &redb::WriteTransaction) -> Result<(), Failure> {
    let bad = |what: String| Failure(what);
    let mut sessions = w.open_table(SESSIONS)?;
    let rows: Vec<(String, Vec<u8>)> = sessions
        .iter()?
        .map(|r| r.map(|(k, v)| (k.value().to_string(), v.value().to_vec())))
        .collect::<Result<_, _>>()?;
    for (id, v) in rows {
        let (token, config) =
            legacy::decode_session(&v).ok_or_else(|| bad(format!("session {id}: token")))?;
        let config = proto::SessionConfig::decode(config)
            .map_err(|e| bad(format!("session {id}: config: {e}")))?;
        let rec = SessionRecord {
            token,
            config: Some(config),
        };
        sessions.insert(id.as_str(), encode(&rec).as_slice())?;
    }
    let mut lines = w.open_table(LINES)?;
    let rows: Vec<((String, u64), Vec<u8>)> = lines
        .iter()?
        .map(|r| {
            r.map(|(k, v)| {
                let (id, seq) = k.value();
                ((id.to_string(), seq), v.value().to_vec())
            })
        })
        .collect::<Result<_, _>>()?;
    for ((id, seq), v) in rows {
        let line =
            legacy::decode_line(&v).ok_or_else(|| bad(format!("session {id}: line {seq}")))?;
        lines.insert(
            (id.as_str(), seq),
            encode(&LineRecord::from(&line)).as_slice(),
        )?;
    }
    let mut models = w.open_table(MODELS)?;
    let rows: Vec<(String, Vec<u8>)> = models
        .iter()?
        .map(|r| r.map(|(k, v)| (k.value().to_string(), v.value().to_vec())))
        .collect::<Result<_, _>>()?;
    for (id, v) in rows {
        let (h, st, seq) =
            legacy::decode_model(&v).ok_or_else(|| bad(format!("session {id}: the model")))?;
        models.insert(
            id.as_str(),
            encode(&ModelRecord::new(&h, st, seq)).as_slice(),
        )?;
    }
    w.open_table(META)?.insert("format", FORMAT)?;
    Ok(())
}

impl Store for DiskStore {
    fn create(&self, id: &str, token: &str, config: &SessionConfig) -> Result<(), StoreError> {
        let v = encode(&SessionRecord {
            token: token.to_string(),
            config: Some(config.into()),
        });
        self.write(|w| {
            w.open_table(SESSIONS)?.insert(id, v.as_slice())?;
            Ok(())
        })
    }

    fn commit_line(&self, id: &str, line: &ScanLine) -> Result<(), StoreError> {
        let v = encode(&LineRecord::from(line));
        self.write(|w| {
            if w.open_table(SESSIONS)?.get(id)?.is_none() {
                return Err(Failure(format!("no session {id}")));
            }
            let mut lines = w.open_table(LINES)?;
            let seq = last_seq(&lines, id)? + 1;
            lines.insert((id, seq), v.as_slice())?;
            Ok(())
        })
    }

    fn save_model(
        &self,
        id: &str,
        hyp: &Hyperparameters,
        state: ModelState,
    ) -> Result<(), StoreError> {
        self.write(|w| {
            if w.open_table(SESSIONS)?.get(id)?.is_none() {
                return Err(Failure(format!("no session {id}")));
            }
            let seq = last_seq(&w.open_table(LINES)?, id)?;
            let v = encode(&ModelRecord::new(hyp, state, seq));
            w.open_table(MODELS)?.insert(id, v.as_slice())?;
            Ok(())
        })
    }

    fn remove(&self, id: &str) -> Result<(), StoreError> {
        self.write(|w| {
            w.open_table(SESSIONS)?.remove(id)?;
            w.open_table(MODELS)?.remove(id)?;
            w.open_table(LINES)?
                .retain_in((id, 0)..=(id, u64::MAX), |_, _| false)?;
            Ok(())
        })
    }

    fn load_all(&self) -> Result<Vec<StoredSession>, StoreError> {
        let load = || -> Result<Vec<StoredSession>, Failure> {
            let r = self.db.begin_read().map_err(|e| Failure(e.to_string()))?;
            let sessions = r.open_table(SESSIONS)?;
            let lines_t = r.open_table(LINES)?;
            let models = r.open_table(MODELS)?;
            let mut out = Vec::with_capacity(sessions.len()? as usize);
            for row in sessions.iter()? {
                let (k, v) = row?;
                let id = k.value().to_string();
                let bad = |what: &str| Failure(format!("session {id}: {what}"));
                let rec =
                    SessionRecord::decode(v.value()).map_err(|e| bad(&format!("record: {e}")))?;
                let config = rec.config.as_ref().ok_or_else(|| bad("no config"))?;
                let config =
                    SessionConfig::try_from(config).map_err(|e| bad(&format!("config: {e}")))?;
                let mut lines = Vec::new();
                let mut last = 0;
                for row in lines_t.range((id.as_str(), 0)..=(id.as_str(), u64::MAX))? {
                    let (k, v) = row?;
                    last = k.value().1;
                    let line = LineRecord::decode(v.value()).map_err(|_| bad("a line"))?;
                    lines.push(ScanLine::from(line));
                }
                let (hyperparameters, model_version, points_anchor) =
                    match models.get(id.as_str())? {
                        None => (None, lines.len() as u64, None),
                        Some(v) => {
                            let (h, st, seq) = ModelRecord::decode(v.value())
                                .ok()
                                .and_then(ModelRecord::into_model)
                                .ok_or_else(|| bad("the model"))?;
                            // Each line committed after the save built at most one model.
                            (
                                Some(h),
                                st.version + last.saturating_sub(seq),
                                st.points_anchor,
                            )
                        }
                    };
                out.push(StoredSession {
                    id,
                    token: rec.token,
                    config,
                    lines,
                    hyperparameters,
                    model_version,
                    points_anchor,
                });
            }
            Ok(out)
        };
        load().map_err(|e| self.e(format!("reading the store: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use faer::Mat;

    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("sqdm-disk-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn line(k: u32, x: f64) -> ScanLine {
        ScanLine {
            index: k,
            values: vec![x, -x, f64::MIN_POSITIVE, 1e300],
            valid: vec![true, false, true, true],
            budget: Duration::from_nanos(1_234_567_891),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        }
    }

    #[test]
    fn a_data_dir_that_is_a_file_is_refused_by_name() {
        let file = tmp("is-a-file");
        std::fs::write(&file, b"x").unwrap();
        let e = DiskStore::open(&file).unwrap_err().to_string();
        assert!(e.contains(&file.display().to_string()), "{e}");
        assert!(e.contains("is a file, not a directory"), "{e}");
        std::fs::remove_file(&file).unwrap();
    }

    #[test]
    fn lines_and_models_survive_a_reopen_bit_for_bit() {
        let dir = tmp("reopen");
        let cfg = SessionConfig {
            label: "scan 7".into(),
            seed: 42,
            ..Default::default()
        };
        let hyp = Hyperparameters {
            log_ell: vec![0.1, -0.3],
            log_sf: 1.0 / 3.0,
            log_sn: -2.0,
            mean: 0.7,
            points: Some(Mat::from_fn(3, 2, |i, j| (i * 2 + j) as f64 / 7.0)),
        };
        {
            let s = DiskStore::open(&dir).unwrap();
            s.create("a", "tok-a", &cfg).unwrap();
            s.create("b", "tok-b", &cfg).unwrap();
            s.commit_line("a", &line(0, 0.1)).unwrap();
            s.commit_line("a", &line(1, 0.2)).unwrap();
            s.save_model(
                "a",
                &hyp,
                ModelState {
                    version: 5,
                    points_anchor: Some(1),
                },
            )
            .unwrap();
            s.commit_line("a", &line(0, 0.3)).unwrap();
            s.commit_line("b", &line(3, 0.4)).unwrap();
            assert!(s.commit_line("zz", &line(0, 0.0)).is_err());
            // Two opens of one store: the second is refused, naming the file.
            let e = DiskStore::open(&dir).unwrap_err();
            assert!(
                e.to_string().contains(FILE_NAME) && e.to_string().contains("already open"),
                "{e}"
            );
        }
        let s = DiskStore::open(&dir).unwrap();
        let mut all = s.load_all().unwrap();
        all.sort_by(|x, y| x.id.cmp(&y.id));
        assert_eq!(all.len(), 2);
        let a = &all[0];
        assert_eq!((a.id.as_str(), a.token.as_str()), ("a", "tok-a"));
        assert_eq!(a.config, cfg);
        assert_eq!(a.lines, vec![line(0, 0.1), line(1, 0.2), line(0, 0.3)]);
        assert_eq!(a.hyperparameters.as_ref(), Some(&hyp));
        // Saved at version 5 after 2 lines; 1 line since.
        assert_eq!(a.model_version, 6);
        assert_eq!(a.points_anchor, Some(1));
        assert_eq!(all[1].lines, vec![line(3, 0.4)]);
        assert_eq!(all[1].hyperparameters, None);
        s.remove("a").unwrap();
        let all = s.load_all().unwrap();
        assert_eq!(all.len(), 1);
        assert_eq!(all[0].id, "b");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(s.path()).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        drop(s);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn garbage_and_foreign_files_are_refused_by_name() {
        let dir = tmp("garbage");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(FILE_NAME);
        let mut junk = b"SQLite format 3\0".to_vec();
        junk.extend((0..8192u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
        std::fs::write(&path, &junk).unwrap();
        let e = DiskStore::open(&dir).unwrap_err();
        assert!(e.to_string().contains(path.to_str().unwrap()), "{e}");
        assert!(e.to_string().contains("corrupt or another format"), "{e}");

        // A valid redb database of someone else.
        std::fs::remove_file(&path).unwrap();
        {
            let db = Database::create(&path).unwrap();
            let w = db.begin_write().unwrap();
            w.open_table(TableDefinition::<u64, u64>::new("other"))
                .unwrap()
                .insert(1, 2)
                .unwrap();
            w.commit().unwrap();
        }
        let e = DiskStore::open(&dir).unwrap_err();
        assert!(e.to_string().contains("another program"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn damaged_records_are_errors_not_panics() {
        assert!(LineRecord::decode(&[0xff, 0xff, 0xff][..]).is_err());
        let b = encode(&LineRecord::from(&line(2, 1.0)));
        assert_eq!(
            LineRecord::decode(b.as_slice()).map(ScanLine::from),
            Ok(line(2, 1.0))
        );
        assert!(LineRecord::decode(&b[..b.len() - 3]).is_err());
        // A point matrix whose shape does not match its values.
        let mut m = ModelRecord::new(
            &Hyperparameters {
                log_ell: vec![0.0],
                log_sf: 0.0,
                log_sn: -1.0,
                mean: 0.0,
                points: Some(Mat::from_fn(2, 2, |i, j| (i + j) as f64)),
            },
            ModelState::default(),
            0,
        );
        m.points.as_mut().unwrap().rows = 3;
        assert!(m.into_model().is_none());
    }

    /// What one store write per pixel chunk would cost (docs/design/durable-pixels.md): a one-pixel
    /// record committed durably (as `commit_line` does: fsync'd before it returns) and, for
    /// comparison, committed without fsync (`Durability::None`, which redb rolls back at the
    /// next open after a crash, so it would not make a chunk survive a SIGKILL). Prints p50 and
    /// p99; run by hand:
    /// `cargo test --lib store::disk::tests::chunk_write_cost -- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, run by hand"]
    fn chunk_write_cost() {
        let dir = tmp("chunk-cost");
        let s = DiskStore::open(&dir).unwrap();
        s.create("a", "t", &SessionConfig::default()).unwrap();
        let one = ScanLine {
            index: 0,
            values: vec![0.5],
            valid: vec![true],
            budget: Duration::from_secs(1),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        };
        let quantiles = |mut t: Vec<Duration>| {
            t.sort();
            let q = |p: f64| t[((t.len() - 1) as f64 * p) as usize].as_secs_f64() * 1e6;
            (q(0.5), q(0.99))
        };
        let n = 300;
        let durable: Vec<Duration> = (0..n)
            .map(|_| {
                let t0 = std::time::Instant::now();
                s.commit_line("a", &one).unwrap();
                t0.elapsed()
            })
            .collect();
        let v = encode(&LineRecord::from(&one));
        let lazy: Vec<Duration> = (0..n as u64)
            .map(|k| {
                let t0 = std::time::Instant::now();
                let mut w = s.db.begin_write().unwrap();
                w.set_durability(redb::Durability::None);
                w.open_table(LINES)
                    .unwrap()
                    .insert(("b", k), v.as_slice())
                    .unwrap();
                w.commit().unwrap();
                t0.elapsed()
            })
            .collect();
        let (d50, d99) = quantiles(durable);
        let (l50, l99) = quantiles(lazy);
        println!(
            "one-pixel record, {n} commits: durable p50 {d50:.0} us p99 {d99:.0} us; \
             Durability::None p50 {l50:.0} us p99 {l99:.0} us"
        );
        drop(s);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// What `tests/fixtures/store-v1-sessions.redb.gz` holds. It was written by the v1 store
    /// (commit ae1c4af's parent) with: session `fixture-session-0001` (token
    /// `token-of-the-fixture-session`, the filled-in FITC config of an 8 x 6 grid at pitch
    /// 1 x 2 nm from (10, -5), seed 7, a label) with lines 0, 1 (pixel 3 invalid), a model
    /// saved at version 3, anchor 0, then line 0 again 0.5 V higher; session
    /// `fixture-session-0002` (token `token-two`, same config) with line 2 and no model.
    fn fixture_line(k: u32, shift: f64) -> ScanLine {
        ScanLine {
            index: k,
            values: (0..8)
                .map(|i| (0.5 * f64::from(i)).sin() + 0.2 * f64::from(k) + shift)
                .collect(),
            valid: (0..8).map(|i| i != 3 || k != 1).collect(),
            budget: Duration::from_nanos(1_234_567_891),
            feedforward: Vec::new(),
            pixel_dwell_s: None,
        }
    }

    fn open_fixture(dir: &Path) {
        use std::io::Read;
        let gz = std::fs::read(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/store-v1-sessions.redb.gz"
        ))
        .unwrap();
        let mut bytes = Vec::new();
        flate2::read::GzDecoder::new(gz.as_slice())
            .read_to_end(&mut bytes)
            .unwrap();
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(FILE_NAME), bytes).unwrap();
    }

    #[test]
    fn a_store_of_the_first_format_is_migrated_when_opened_and_reads_the_same() {
        let dir = tmp("v1");
        open_fixture(&dir);
        let check = |s: &DiskStore| {
            let mut all = s.load_all().unwrap();
            all.sort_by(|x, y| x.id.cmp(&y.id));
            assert_eq!(all.len(), 2);
            let a = &all[0];
            assert_eq!(
                (a.id.as_str(), a.token.as_str()),
                ("fixture-session-0001", "token-of-the-fixture-session")
            );
            let spec = crate::session::SessionSpec::new(
                Some(&a.config),
                &crate::session::SessionDefaults::default(),
            )
            .unwrap();
            assert_eq!(spec.grid.pixels_per_line, 8);
            assert_eq!((spec.grid.pitch_y, spec.grid.origin_x), (2.0, 10.0));
            assert_eq!(spec.seed, 7);
            assert_eq!(spec.active_lines, 5);
            assert_eq!(spec.label, "fixture written by the store-v1 format");
            assert_eq!(
                a.lines,
                vec![
                    fixture_line(0, 0.0),
                    fixture_line(1, 0.0),
                    fixture_line(0, 0.5)
                ]
            );
            let h = a.hyperparameters.as_ref().unwrap();
            assert_eq!(h.log_ell, vec![0.7]);
            assert_eq!((h.log_sf, h.log_sn, h.mean), (-0.25, -3.0, 0.125));
            let p = h.points.as_ref().unwrap();
            assert_eq!((p.nrows(), p.ncols()), (5, 2));
            for i in 0..5 {
                for j in 0..2 {
                    let want = 10.0 + i as f64 * 1.5 + j as f64 * (-5.0 + 0.5 * i as f64);
                    assert_eq!(p[(i, j)], want);
                }
            }
            // Saved at version 3 after 2 lines; 1 line since.
            assert_eq!(a.model_version, 4);
            assert_eq!(a.points_anchor, Some(0));
            let b = &all[1];
            assert_eq!(b.token, "token-two");
            assert_eq!(b.lines, vec![fixture_line(2, 0.0)]);
            assert_eq!((b.hyperparameters.as_ref(), b.model_version), (None, 1));
        };
        {
            let s = DiskStore::open(&dir).unwrap();
            check(&s);
            // The migrated store takes new records in the new format.
            s.commit_line("fixture-session-0002", &fixture_line(3, 0.0))
                .unwrap();
        }
        let s = DiskStore::open(&dir).unwrap();
        {
            let r = s.db.begin_read().unwrap();
            let meta = r.open_table(META).unwrap();
            assert_eq!(meta.get("format").unwrap().unwrap().value(), FORMAT);
        }
        let b = s
            .load_all()
            .unwrap()
            .into_iter()
            .find(|x| x.id == "fixture-session-0002")
            .unwrap();
        assert_eq!(b.lines, vec![fixture_line(2, 0.0), fixture_line(3, 0.0)]);
        drop(s);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

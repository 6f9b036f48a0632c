//! What durability costs per line: `commit_line` of one R2-size line (200 pixels) in the
//! in-memory store vs the redb store (one fsync'd transaction per line), and `load_all` of a
//! session with a whole 200 x 200 scan (the restart's read); the redb store with the server's
//! default page cache (32 MiB) and with redb's own default (1 GiB) side by side. The disk numbers are the file
//! system's fsync latency far more than our code, so they depend on the machine's disk.
//!
//! `cargo bench --bench store` (`SQDM_STORE_BENCH_DIR` picks the directory; default: the
//! system temp dir).

use std::hint::black_box;
use std::time::Duration;

use criterion::Criterion;
use sqdm_learner::session::{ScanLine, SessionConfig};
use sqdm_learner::store::{DiskStore, MemoryStore, Store};

fn line(k: u32) -> ScanLine {
    ScanLine {
        index: k % 200,
        values: (0..200).map(|i| -1.0 + 1e-3 * f64::from(i + k)).collect(),
        valid: vec![true; 200],
        budget: Duration::from_secs(9),
        feedforward: Vec::new(),
        pixel_dwell_s: None,
    }
}

fn main() {
    let dir = std::env::var_os("SQDM_STORE_BENCH_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
        .join(format!("sqdm-store-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let disk = DiskStore::open(&dir.join("default")).expect("store opens");
    let disk_1g = DiskStore::open_with_cache(&dir.join("cache-1g"), 1 << 30).expect("store opens");
    let mem = MemoryStore::new();
    let cfg = SessionConfig::default();
    let mut c = Criterion::default()
        .configure_from_args()
        .sample_size(30)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let mut g = c.benchmark_group("commit_line_200px");
    for (name, store) in [
        ("memory", &mem as &dyn Store),
        ("redb_fsync", &disk),
        ("redb_fsync_cache_1g", &disk_1g),
    ] {
        store.create("bench", "t", &cfg).unwrap();
        let mut k = 0;
        g.bench_function(name, |b| {
            b.iter(|| {
                k += 1;
                store.commit_line("bench", black_box(&line(k))).unwrap();
            })
        });
        store.remove("bench").unwrap();
    }
    g.finish();

    for (name, store) in [
        ("load_all_200_lines_redb", &disk),
        ("load_all_200_lines_redb_cache_1g", &disk_1g),
    ] {
        store.create("scan", "t", &cfg).unwrap();
        for k in 0..200 {
            store.commit_line("scan", &line(k)).unwrap();
        }
        c.bench_function(name, |b| b.iter(|| black_box(store.load_all().unwrap())));
    }
    drop((disk, disk_1g));
    let _ = std::fs::remove_dir_all(&dir);
}

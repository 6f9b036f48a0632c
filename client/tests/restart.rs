//! A simulated scan rides out a learner restart: the real `sqdm-learner` binary on its
//! `--data-dir` (loopback) is SIGKILLed by PID mid-scan and started again on the same address a
//! few lines later. The scan must complete; the lines in between go on the fallback feedforward
//! (previous line), marked `learner_unavailable` in lines.csv; after the restart the learner
//! predicts again (the session re-opened, the missing lines resent).
//!
//! The server binary is the workspace's `target/<profile>/sqdm-learner`, which `cargo test
//! --workspace` builds (the learner crate's own integration tests need it); `SQDM_LEARNER_BIN`
//! names another.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, mpsc};
use std::time::Duration;

use sqdm_client::esc::EscConfig;
use sqdm_client::feedforward::FfKind;
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::run::{Job, run_job, write_outputs};
use sqdm_client::scan::ScanConfig;
use sqdm_client::source::Source;
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

fn server_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("SQDM_LEARNER_BIN") {
        return p.into();
    }
    // target/<profile>/deps/restart-<hash> -> target/<profile>/sqdm-learner
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .and_then(Path::parent)
        .map(|d| d.join("sqdm-learner"))
        .unwrap();
    assert!(
        bin.is_file(),
        "{} is not built: run `cargo test --workspace` (or `cargo build -p sqdm-learner`), or set \
         SQDM_LEARNER_BIN",
        bin.display()
    );
    bin
}

/// One run of the server binary. It picks its own port on the first start (a port chosen by the
/// test and released before the server binds it can be taken by the other test's server in
/// between) and says which in its JSON "serving" log line; a restart reuses that address.
/// Everything the binary writes is kept, so a failure can show it.
struct Learner {
    child: Child,
    log: Arc<Mutex<String>>,
}

impl Learner {
    fn start(
        bin: &Path,
        addr: Option<SocketAddr>,
        data: &Path,
    ) -> (Self, mpsc::Receiver<(SocketAddr, SocketAddr)>) {
        let grpc = addr.map_or_else(|| "127.0.0.1:0".to_owned(), |a| a.to_string());
        let mut child = Command::new(bin)
            .args(["serve", "--grpc-addr", &grpc, "--log-format", "json"])
            .args(["--http-addr", "127.0.0.1:0", "--fit-threads", "1"])
            .arg("--data-dir")
            .arg(data)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the server binary starts");
        let log = Arc::new(Mutex::new(String::new()));
        let (serving, rx) = mpsc::channel();
        let out = BufReader::new(child.stdout.take().unwrap());
        let err = BufReader::new(child.stderr.take().unwrap());
        let sink = log.clone();
        std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                let v: serde_json::Value = serde_json::from_str(&l).unwrap_or_default();
                let addr = |k: &str| v["fields"][k].as_str().and_then(|a| a.parse().ok());
                if v["fields"]["message"] == "sqdm-learner serving"
                    && let (Some(g), Some(h)) = (addr("grpc_addr"), addr("http_addr"))
                {
                    let _ = serving.send((g, h));
                }
                sink.lock().unwrap().push_str(&format!("{l}\n"));
            }
        });
        let sink = log.clone();
        std::thread::spawn(move || {
            for l in err.lines().map_while(Result::ok) {
                sink.lock().unwrap().push_str(&format!("stderr: {l}\n"));
            }
        });
        (Self { child, log }, rx)
    }

    /// Starts the binary on a port of its choosing (or `addr`) and waits until it serves there:
    /// the gRPC and HTTP addresses it bound.
    fn serving(
        bin: &Path,
        addr: Option<SocketAddr>,
        data: &Path,
    ) -> (Self, SocketAddr, SocketAddr) {
        let (mut s, rx) = Self::start(bin, addr, data);
        match rx.recv_timeout(Duration::from_secs(30)) {
            Ok((grpc, http)) => (s, grpc, http),
            Err(_) => {
                let status = s.child.try_wait();
                panic!(
                    "the server does not serve ({status:?}); it wrote:\n{}",
                    s.log()
                );
            }
        }
    }

    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// SIGKILL to its PID.
    fn kill(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_simulated_scan_survives_a_learner_restart_mid_scan() {
    // The learner source logs why it gives up on a reconnect; a failure shows it.
    let _ = tracing_subscriber::fmt()
        .with_test_writer()
        .with_env_filter("sqdm_client=info")
        .try_init();
    let bin = server_bin();
    let data = std::env::temp_dir().join(format!("sqdm-client-restart-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    let (first, addr, _) = Learner::serving(&bin, None, &data);
    let logs = Arc::new(Mutex::new(vec![first.log.clone()]));
    let server = Arc::new(Mutex::new(Some(first)));
    let client = sqdm_learner_client::connect(&format!("http://{addr}"))
        .await
        .unwrap_or_else(|e| {
            panic!(
                "{e}; the server wrote:\n{}",
                server.lock().unwrap().as_ref().unwrap().log()
            )
        });

    let cfg = SurfaceConfig {
        kind: SurfaceKind::R1,
        pixels_x: Some(24),
        pitch_nm: Some(0.135),
        ..Default::default()
    };
    let surface = Arc::new(Surface::build(&cfg, &PlantConfig::default()).unwrap());
    let job = Job {
        dip: Dip::Plus,
        source: Source::FITC,
        plant: PlantConfig::default(),
        esc: EscConfig::default(),
        // 24 lines, 5 s a line: the learner has a 2.5 s backward scan per line (the lines
        // without it wait that long trying to reconnect; the others are answered sooner).
        scan: ScanConfig {
            scan_time_s: 120.0,
            seed: 4,
            ..Default::default()
        },
        learner: Default::default(),
    };
    // Killed after line 6, back after line 9 (the progress callback runs between lines).
    let (srv, b, d, l) = (server.clone(), bin.clone(), data.clone(), logs.clone());
    let (report, outcome) = run_job(surface.clone(), job, Some(client), move |done, _| {
        let mut g = srv.lock().unwrap();
        if done == 6 {
            g.take().expect("running").kill();
        } else if done == 9 {
            // Not waited for: the scan's reconnect finds it when it serves.
            let (s, _) = Learner::start(&b, Some(addr), &d);
            l.lock().unwrap().push(s.log.clone());
            *g = Some(s);
        }
    })
    .await
    .unwrap();
    // What both runs of the binary wrote, for the assertions' messages.
    let wrote = || {
        let runs = logs.lock().unwrap();
        runs.iter()
            .map(|r| r.lock().unwrap().clone())
            .collect::<Vec<_>>()
            .join("--- restarted ---\n")
    };

    let lines = &report.lines;
    let kinds: Vec<_> = lines.iter().map(|l| l.ff_kind).collect();
    assert!(
        report.completed,
        "{:?} {kinds:?}; the server wrote:\n{}",
        report.aborted,
        wrote()
    );
    let down: Vec<usize> = lines
        .iter()
        .filter(|l| l.learner.as_ref().is_some_and(|s| s.learner_unavailable))
        .map(|l| l.line)
        .collect();
    eprintln!("lines without the learner: {down:?}; kinds {kinds:?}");
    assert!(!down.is_empty(), "some lines ran without the learner");
    assert!(
        down.iter().all(|&k| (6..=14).contains(&k)),
        "only lines around the outage went without it: {down:?}"
    );
    for &k in &down {
        assert_eq!(lines[k].ff_kind, FfKind::Fallback, "line {k}");
    }
    let last_down = *down.iter().max().unwrap();
    assert!(
        lines[last_down + 1..]
            .iter()
            .any(|l| matches!(l.ff_kind, FfKind::Refined | FfKind::Provisional)),
        "after the restart the learner predicts again (down: {down:?}); the server wrote:\n{}",
        wrote()
    );
    let sum = report.learner_summary.as_ref().unwrap();
    assert_eq!(sum.unavailable, down.len());

    let dir = data.join("out");
    write_outputs(&dir, &surface, &report, &outcome).unwrap();
    let csv = std::fs::read_to_string(dir.join("lines.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| *h == "learner_unavailable")
        .unwrap_or_else(|| panic!("no learner_unavailable column: {header:?}"));
    let marked = csv
        .lines()
        .skip(1)
        .filter(|l| l.split(',').nth(col) == Some("true"))
        .count();
    assert_eq!(marked, down.len(), "{csv}");

    if let Some(mut s) = server.lock().unwrap().take() {
        s.kill();
    }
    let _ = std::fs::remove_dir_all(&data);
}

/// `sqdm_lines_received_total` from the server's /metrics (0 if it cannot be read).
async fn lines_received(http: SocketAddr) -> f64 {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let Ok(mut s) = tokio::net::TcpStream::connect(http).await else {
        return 0.0;
    };
    let _ = s
        .write_all(b"GET /metrics HTTP/1.0\r\nHost: t\r\n\r\n")
        .await;
    let mut body = String::new();
    let _ = s.read_to_string(&mut body).await;
    body.lines()
        .find_map(|l| l.strip_prefix("sqdm_lines_received_total "))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_load_test_resumes_its_sessions_after_a_learner_restart() {
    let bin = server_bin();
    let data = std::env::temp_dir().join(format!("sqdm-load-restart-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&data);
    let (mut server, addr, http) = Learner::serving(&bin, None, &data);
    let client = sqdm_learner_client::connect(&format!("http://{addr}"))
        .await
        .unwrap_or_else(|e| panic!("{e}; the server wrote:\n{}", server.log()));
    // 80 lines of 0.25 s: every image outlasts the 12 s run, so each microscope keeps one
    // session through the restart.
    let cfg = sqdm_client::load::LoadConfig {
        microscopes: 2,
        duration_s: 12.0,
        line_period_s: 0.25,
        pixels: 80,
        ..Default::default()
    };
    let run = tokio::spawn(sqdm_client::load::run(client, cfg));
    // The kill comes once the server holds 3 lines of each microscope (an event, not a time).
    loop {
        assert!(!run.is_finished(), "the load ended before the kill");
        if lines_received(http).await >= 6.0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.kill();
    let (mut server, _, http) = Learner::serving(&bin, Some(addr), &data);
    let r = run.await.unwrap().unwrap();
    eprintln!("{r:?}");
    // One break per microscope, each resumed: no new session, no failed CreateSession.
    assert_eq!(r.resumes, 2, "{r:?}");
    assert_eq!(r.errors, r.resumes, "{:?}", r.error_samples);
    assert!(
        r.error_samples.iter().all(|e| e.contains("resuming")),
        "{:?}",
        r.error_samples
    );
    // Every line the server had acknowledged survived the SIGKILL (the disk store), and each
    // session held every line sent when its run ended.
    assert_eq!(r.lines_lost, 0, "{r:?}");
    assert_eq!(r.lines_missing_at_close, 0, "{r:?}");
    // The restarted server took lines (resent ones and new ones).
    assert!(lines_received(http).await > 0.0, "{r:?}");
    server.kill();
    let _ = std::fs::remove_dir_all(&data);
}

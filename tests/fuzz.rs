//! A seeded, bounded fuzz of what a client can send, driven as a stateful mix over live
//! sessions: configs with every field fuzzed (the ESC lag fields over their whole accepted range,
//! extremes included, and past it), lines, rescans of older lines, pixel chunks (in order and
//! wild), reconnects, dropped streams, closes, Predict and GetSession. In-process server on
//! 127.0.0.1 port 0.
//!
//! Every status and every in-stream `ScanError` is counted by code (printed at the end). The run
//! fails on INTERNAL or UNKNOWN anywhere (unary status, in-stream error, a stream's end status),
//! on a non-finite served value or negative variance, and on a served mean outside the envelope:
//! |mean| <= 100 V (the wire's limit for a measured value) for every prediction a session serves.
//! The faults are gathered, not stopped at, so one run shows every kind it found.
//!
//! `SQDM_FUZZ_SEED` and `SQDM_FUZZ_STEPS` run another seed or a longer run; each wait is bounded
//! (`WAIT`) and so is the whole run (`RUN_BOUND`).

use std::collections::BTreeMap;
use std::time::Duration;

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqdm_learner::proto::learner_client::LearnerClient;
use sqdm_learner::proto::{self, scan_request, scan_response};
use sqdm_learner::server::{self, RunningServer, ServeConfig};
use sqdm_learner::service::Limits;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic::{Code, Streaming};

/// The longest wait for one answer.
const WAIT: Duration = Duration::from_secs(20);
/// The whole run.
const RUN_BOUND: Duration = Duration::from_secs(600);
/// |mean| of every served value at most, V.
const ENVELOPE_V: f64 = 100.0;
/// Live sessions the driver keeps at most (it closes one to make room).
const MAX_LIVE: usize = 10;

fn env_or(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

async fn start() -> RunningServer {
    server::start(ServeConfig {
        fit_threads: 1,
        limits: Limits {
            max_sessions: 200,
            max_message_bytes: 256 << 10,
            ..Limits::default()
        },
        default_budget: Duration::from_millis(200),
        default_max_evaluations: 3,
        drain: Duration::from_secs(1),
        unready_grace: Duration::ZERO,
        // Pixel chunks come as fast as the driver sends them.
        max_chunks_per_second: 0.0,
        ..ServeConfig::loopback()
    })
    .await
    .expect("the server starts")
}

/// The served-value bounds of one session.
#[derive(Clone, Copy, Debug)]
struct Envelope {
    lo: f64,
    hi: f64,
}

impl Envelope {
    /// The config's bias limits when set (both 0 = unset), else the wire's limit.
    fn of(cfg: &proto::SessionConfig) -> Self {
        if cfg.bias_min_v != 0.0 || cfg.bias_max_v != 0.0 {
            Self {
                lo: cfg.bias_min_v,
                hi: cfg.bias_max_v,
            }
        } else {
            Self {
                lo: -ENVELOPE_V,
                hi: ENVELOPE_V,
            }
        }
    }
}

/// Counts by code and the faults found.
#[derive(Default)]
struct Tally {
    codes: BTreeMap<String, u32>,
    faults: Vec<String>,
    fault_kinds: BTreeMap<String, u32>,
    served_values: u64,
}

impl Tally {
    fn count(&mut self, key: String) {
        *self.codes.entry(key).or_default() += 1;
    }

    fn fault(&mut self, kind: &str, detail: String) {
        *self.fault_kinds.entry(kind.to_string()).or_default() += 1;
        if self.faults.len() < 30 {
            self.faults.push(format!("{kind}: {detail}"));
        }
    }

    fn status(&mut self, what: &str, s: &tonic::Status) {
        self.count(format!("{what} {:?}", s.code()));
        if matches!(s.code(), Code::Internal | Code::Unknown) {
            self.fault(
                &format!("{what} {:?}", s.code()),
                s.message().chars().take(300).collect(),
            );
        }
    }

    fn ok(&mut self, what: &str) {
        self.count(format!("{what} Ok"));
    }

    fn scan_error(&mut self, e: &proto::ScanError) {
        let code = Code::from_i32(e.code as i32);
        self.count(format!("in-stream {code:?}"));
        if matches!(code, Code::Internal | Code::Unknown) {
            self.fault(
                &format!("in-stream {code:?}"),
                format!("line {}: {}", e.line_index, e.message),
            );
        }
    }

    fn values(&mut self, what: &str, env: Envelope, mean: &[f64], var: &[f64]) {
        self.served_values += mean.len() as u64;
        if let Some(v) = mean.iter().find(|v| !v.is_finite()) {
            self.fault(&format!("{what} non-finite mean"), format!("{v}"));
        } else if let Some(v) = mean.iter().find(|&&v| v < env.lo || v > env.hi) {
            self.fault(
                &format!("{what} mean outside the envelope"),
                format!("{v} V not in [{}, {}]", env.lo, env.hi),
            );
        }
        if let Some(v) = var.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
            self.fault(&format!("{what} bad variance"), format!("{v}"));
        }
    }

    /// Checks one Scan response; `Some(kind name)` for the counts.
    fn response(&mut self, env: Envelope, m: &proto::ScanResponse) {
        match &m.kind {
            Some(scan_response::Kind::Prediction(p)) => {
                self.count("prediction".into());
                self.values("line prediction", env, &p.mean, &p.variance);
            }
            Some(scan_response::Kind::PixelPrediction(p)) => {
                self.count("pixel prediction".into());
                self.values(
                    "pixel prediction (current line)",
                    env,
                    &p.current_mean,
                    &p.current_variance,
                );
                self.values(
                    "pixel prediction (next line)",
                    env,
                    &p.next_mean,
                    &p.next_variance,
                );
            }
            Some(scan_response::Kind::Error(e)) => self.scan_error(e),
            Some(scan_response::Kind::LastLine(_)) => self.count("last line".into()),
            Some(scan_response::Kind::Opened(_)) => self.count("opened".into()),
            None => self.count("empty response".into()),
        }
    }
}

fn wild(rng: &mut ChaCha8Rng) -> f64 {
    match rng.random_range(0..10) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => f64::NEG_INFINITY,
        3 => f64::MAX * if rng.random() { 1.0 } else { -1.0 },
        4 => 0.0,
        5 => -f64::MIN_POSITIVE,
        6 => 5e-324,
        7 => rng.random_range(-1e9..1e9),
        _ => rng.random_range(-1e3..1e3),
    }
}

/// A lag value: mostly over the accepted (0, 3600] s (extremes and log-uniform), sometimes 0
/// (unknown) or out of range.
fn lag(rng: &mut ChaCha8Rng, extremes: &[f64]) -> f64 {
    match rng.random_range(0..10) {
        0..=3 => extremes[rng.random_range(0..extremes.len())],
        4..=7 => 10f64.powf(rng.random_range(-9.0..3.5)),
        8 => 0.0,
        _ => wild(rng),
    }
}

/// A config: most often a small valid one with a few fields fuzzed, else every field fuzzed.
fn random_config(rng: &mut ChaCha8Rng) -> proto::SessionConfig {
    let ppl = rng.random_range(2..20);
    let lines = rng.random_range(2..10);
    let mut c = proto::SessionConfig {
        grid: common::grid(ppl, lines),
        dip: rng.random_range(0..3),
        method: rng.random_range(0..7),
        kernel: rng.random_range(0..3),
        active_lines: rng.random_range(0..5),
        optimize: Some(rng.random_bool(0.4)),
        max_evaluations: rng.random_range(0..4),
        seed: rng.random(),
        feedforward: rng.random_range(0..3),
        ..Default::default()
    };
    if rng.random_bool(0.5) {
        c.initial = Some(proto::Hyperparameters {
            length_scales: vec![rng.random_range(0.5..5.0)],
            signal_std: rng.random_range(0.01..1.0),
            noise_std: rng.random_range(1e-4..0.05),
            mean: -1.0,
        });
    }
    // The ESC lag: both set over the accepted range, with its extremes, or one alone.
    if rng.random_bool(0.5) {
        c.pixel_dwell_s = lag(rng, &[5e-324, 1e-12, 1e-8, 1e-6, 1e-3, 1.0, 3600.0]);
        c.esc_tau_s = lag(rng, &[5e-324, 1e-9, 1e-6, 1e-3, 1.0, 10.0, 3600.0]);
        if rng.random_bool(0.1) {
            c.esc_tau_s = 0.0;
        }
    }
    // The selector's fields.
    if rng.random_bool(0.4) {
        c.selection_lines = match rng.random_range(0..4) {
            0 => 0,
            1 => 1,
            2 => rng.random_range(2..70),
            _ => rng.random(),
        };
        c.selection_margin = match rng.random_range(0..4) {
            0 => 0.0,
            1 => rng.random_range(0.0..1.0),
            2 => 1.0,
            _ => wild(rng),
        };
        c.selection_linear_margin = match rng.random_range(0..4) {
            0 => 0.0,
            1 => rng.random_range(0.0..1.0),
            2 => 1.0,
            _ => wild(rng),
        };
    }
    // The guard's limits: valid (-100 <= min < max <= 100, extremes included), one alone, or
    // out of range.
    if rng.random_bool(0.4) {
        let (lo, hi) = match rng.random_range(0..6) {
            0 => (-100.0, 100.0),
            1 => (-1.5, -0.5),
            2 => (-1.0 - 1e-9, -1.0 + 1e-9),
            3 => (rng.random_range(-100.0..0.0), rng.random_range(0.0..100.0)),
            4 => (0.0, rng.random_range(-2.0..2.0)),
            _ => (wild(rng), wild(rng)),
        };
        c.bias_min_v = lo;
        c.bias_max_v = hi;
    }
    if rng.random_bool(0.3) {
        c.max_step_v = match rng.random_range(0..5) {
            0 => 1e-9,
            1 => rng.random_range(0.0..1.0),
            2 => 200.0,
            3 => rng.random_range(0.0..300.0),
            _ => wild(rng),
        };
    }
    if rng.random_bool(0.3) {
        c.fit_budget_fraction = match rng.random_range(0..3) {
            0 => rng.random_range(0.0..=1.0),
            1 => 1e-12,
            _ => wild(rng),
        };
    }
    if rng.random_bool(0.2) {
        c.transport_margin_seconds = Some(match rng.random_range(0..3) {
            0 => rng.random_range(0.0..1.0),
            1 => 0.0,
            _ => wild(rng),
        });
    }
    if rng.random_bool(0.15) {
        c.inducing_ratio = match rng.random_range(0..3) {
            0 => rng.random_range(0.0..=1.0),
            1 => 1e-9,
            _ => wild(rng),
        };
    }
    if rng.random_bool(0.1) {
        c.inducing_inputs = (0..rng.random_range(1..6))
            .map(|_| proto::Point {
                x: rng.random_range(0.0..f64::from(ppl)),
                y: if rng.random_bool(0.8) {
                    rng.random_range(0.0..f64::from(lines))
                } else {
                    wild(rng)
                },
            })
            .collect();
    }
    if rng.random_bool(0.1) {
        c.sod = Some(proto::SodOptions {
            active_size: rng.random_range(0..64),
            ..Default::default()
        });
    }
    if rng.random_bool(0.15) {
        c.priors = (0..rng.random_range(1..3))
            .map(|_| proto::Prior {
                parameter: ["log_ell", "log_sf", "log_sn", "mean", "bogus"][rng.random_range(0..5)]
                    .into(),
                kind: Some(if rng.random() {
                    proto::prior::Kind::Clamped(if rng.random() {
                        rng.random_range(-3.0..1.0)
                    } else {
                        wild(rng)
                    })
                } else {
                    proto::prior::Kind::Gaussian(proto::GaussianPrior {
                        mean: rng.random_range(-3.0..1.0),
                        std: if rng.random() {
                            rng.random_range(0.01..2.0)
                        } else {
                            wild(rng)
                        },
                    })
                }),
            })
            .collect();
    }
    if rng.random_bool(0.1) {
        // Any field at all out of range.
        match rng.random_range(0..6) {
            0 => c.grid.as_mut().unwrap().pitch_x = wild(rng),
            1 => c.grid.as_mut().unwrap().origin_y = wild(rng),
            2 => c.dip = rng.random_range(-2..8),
            3 => c.method = rng.random_range(-2..12),
            4 => c.kernel = rng.random_range(-2..8),
            _ => c.feedforward = rng.random_range(-2..8),
        }
    }
    c
}

/// One live session and, when open, its stream.
struct Live {
    id: String,
    token: String,
    ppl: u32,
    lines: u32,
    env: Envelope,
    lagged: bool,
    stream: Option<(
        mpsc::Sender<proto::ScanRequest>,
        Streaming<proto::ScanResponse>,
    )>,
    /// The next line to scan in order, and how many of its pixels were sent as chunks.
    next_line: u32,
    pixels: u32,
    /// Whether the line in progress carries feedforward values (all its chunks or none).
    chunk_ff: bool,
    /// The range of the means served since the envelope was last read.
    served: Option<(f64, f64)>,
}

/// Widens `range` to take in the finite values of `mean`.
fn widen(range: &mut Option<(f64, f64)>, mean: &[f64]) {
    for &v in mean.iter().filter(|v| v.is_finite()) {
        let (lo, hi) = range.get_or_insert((v, v));
        *lo = lo.min(v);
        *hi = hi.max(v);
    }
}

/// The means served since the last check lie within the envelope the session reports now.
async fn check_envelope(c: &mut LearnerClient<Channel>, s: &mut Live, t: &mut Tally) {
    let Some((lo, hi)) = s.served.take() else {
        return;
    };
    let Ok(info) = common::get_session(c, s.id.clone(), s.token.clone()).await else {
        return;
    };
    let (elo, ehi) = (info.envelope_min_v, info.envelope_max_v);
    let tol = 1e-9 * (1.0 + elo.abs().max(ehi.abs()));
    if ehi > elo && (lo < elo - tol || hi > ehi + tol) {
        t.fault(
            "served mean outside the session's envelope",
            format!("[{lo}, {hi}] V not in [{elo}, {ehi}]"),
        );
    }
}

/// The surface's value at pixel `i` of line `k`, V.
fn surface(i: u32, k: u32) -> f64 {
    -1.0 + 0.2 * (f64::from(i) / 3.0 + f64::from(k) / 2.0).sin()
}

fn feedforward(rng: &mut ChaCha8Rng, v: f64) -> f64 {
    match rng.random_range(0..10) {
        0 => v + rng.random_range(-5.0..5.0),
        1 => wild(rng),
        _ => v + rng.random_range(-0.05..0.05),
    }
}

fn valid_line(rng: &mut ChaCha8Rng, s: &Live, k: u32) -> proto::ScanLine {
    let values: Vec<f64> = (0..s.ppl)
        .map(|i| surface(i, k) + rng.random_range(-1e-3..1e-3))
        .collect();
    let valid = if rng.random_bool(0.15) {
        (0..s.ppl).map(|_| rng.random_bool(0.8)).collect()
    } else {
        Vec::new()
    };
    let feedforward = if s.lagged && rng.random_bool(0.7) {
        values.iter().map(|&v| feedforward(rng, v)).collect()
    } else {
        Vec::new()
    };
    proto::ScanLine {
        line_index: k,
        values,
        valid,
        budget_seconds: if rng.random_bool(0.8) {
            rng.random_range(0.05..0.3)
        } else {
            0.0
        },
        feedforward,
        ..Default::default()
    }
}

fn wild_line(rng: &mut ChaCha8Rng, s: &Live) -> proto::ScanLine {
    let n = if rng.random_bool(0.6) {
        s.ppl as usize
    } else {
        rng.random_range(0..40)
    };
    proto::ScanLine {
        line_index: if rng.random_bool(0.8) {
            rng.random_range(0..s.lines + 1)
        } else {
            rng.random()
        },
        values: (0..n)
            .map(|i| {
                if rng.random_bool(0.85) {
                    surface(i as u32, 0)
                } else {
                    wild(rng)
                }
            })
            .collect(),
        valid: if rng.random_bool(0.7) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2))
                .map(|_| rng.random())
                .collect()
        },
        budget_seconds: if rng.random_bool(0.7) { 0.1 } else { wild(rng) },
        feedforward: if rng.random_bool(0.6) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2)).map(|_| wild(rng)).collect()
        },
        ..Default::default()
    }
}

/// The next in-order chunk of the line in progress (1..=4 pixels).
fn next_chunk(rng: &mut ChaCha8Rng, s: &mut Live) -> proto::ScanPixels {
    if s.pixels == 0 {
        s.chunk_ff = s.lagged && rng.random_bool(0.7);
    }
    let n = rng.random_range(1..=4).min(s.ppl - s.pixels);
    let values: Vec<f64> = (s.pixels..s.pixels + n)
        .map(|i| surface(i, s.next_line) + rng.random_range(-1e-3..1e-3))
        .collect();
    let feedforward = if s.chunk_ff {
        values.iter().map(|&v| feedforward(rng, v)).collect()
    } else {
        Vec::new()
    };
    let chunk = proto::ScanPixels {
        line_index: s.next_line,
        first_pixel: s.pixels,
        valid: if rng.random_bool(0.1) {
            (0..n).map(|_| rng.random_bool(0.7)).collect()
        } else {
            Vec::new()
        },
        values,
        no_prediction: rng.random_bool(0.1),
        budget_seconds: rng.random_range(0.05..0.3),
        feedforward,
        ..Default::default()
    };
    s.pixels += n;
    if s.pixels >= s.ppl {
        s.pixels = 0;
        s.next_line = (s.next_line + 1).min(s.lines);
    }
    chunk
}

fn wild_chunk(rng: &mut ChaCha8Rng, s: &Live) -> proto::ScanPixels {
    let n = rng.random_range(0..s.ppl as usize + 4);
    proto::ScanPixels {
        line_index: if rng.random_bool(0.7) {
            s.next_line
        } else if rng.random() {
            rng.random_range(0..s.lines + 2)
        } else {
            rng.random()
        },
        first_pixel: match rng.random_range(0..4) {
            0 => s.pixels,
            1 => 0,
            2 => rng.random_range(0..s.ppl + 3),
            _ => rng.random(),
        },
        values: (0..n)
            .map(|i| {
                if rng.random_bool(0.8) {
                    surface(i as u32, s.next_line)
                } else {
                    wild(rng)
                }
            })
            .collect(),
        valid: if rng.random_bool(0.7) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2))
                .map(|_| rng.random())
                .collect()
        },
        no_prediction: rng.random_bool(0.2),
        budget_seconds: if rng.random_bool(0.6) { 0.1 } else { wild(rng) },
        feedforward: if rng.random_bool(0.5) {
            Vec::new()
        } else {
            (0..rng.random_range(0..n + 2)).map(|_| wild(rng)).collect()
        },
        ..Default::default()
    }
}

/// What answers a request on the stream.
#[derive(Clone, Copy)]
enum Awaits {
    /// A line: its provisional prediction, `LastLineStored`, or an error about it.
    Line(u32),
    /// A chunk: a pixel prediction of its line or an error about it.
    Chunk(u32),
    /// Nothing in particular: read what comes within a short while.
    Nothing,
}

/// Reads the stream until the answer `awaits` names (or, for `Nothing`, until it is quiet),
/// checking every response. The stream is dropped if it ended.
async fn read_answers(s: &mut Live, awaits: Awaits, t: &mut Tally) {
    let Some((_, rx)) = s.stream.as_mut() else {
        return;
    };
    let wait = match awaits {
        Awaits::Nothing => Duration::from_millis(50),
        _ => WAIT,
    };
    loop {
        match tokio::time::timeout(wait, rx.message()).await {
            Err(_) => {
                if !matches!(awaits, Awaits::Nothing) {
                    t.count("no answer in time".into());
                }
                return;
            }
            Ok(Err(st)) => {
                t.status("stream end", &st);
                s.stream = None;
                return;
            }
            Ok(Ok(None)) => {
                t.ok("stream end");
                s.stream = None;
                return;
            }
            Ok(Ok(Some(m))) => {
                t.response(s.env, &m);
                match &m.kind {
                    Some(scan_response::Kind::Prediction(p)) => widen(&mut s.served, &p.mean),
                    Some(scan_response::Kind::PixelPrediction(p)) => {
                        widen(&mut s.served, &p.current_mean);
                        widen(&mut s.served, &p.next_mean);
                    }
                    _ => {}
                }
                let answered = match (&m.kind, awaits) {
                    (Some(scan_response::Kind::Prediction(p)), Awaits::Line(k)) => {
                        p.source_line == k && p.kind == proto::PredictionKind::Provisional as i32
                    }
                    (Some(scan_response::Kind::LastLine(l)), Awaits::Line(k)) => l.line_index == k,
                    (Some(scan_response::Kind::Error(e)), Awaits::Line(k) | Awaits::Chunk(k)) => {
                        e.line_index == k
                    }
                    (Some(scan_response::Kind::PixelPrediction(p)), Awaits::Chunk(k)) => {
                        p.line_index == k
                    }
                    _ => false,
                };
                if answered {
                    return;
                }
            }
        }
    }
}

async fn open(c: &mut LearnerClient<Channel>, s: &mut Live, t: &mut Tally) {
    s.stream = None;
    let (tx, rx) = mpsc::channel(64);
    tx.send(common::open_request(&s.id, &s.token))
        .await
        .unwrap();
    let resp = tokio::time::timeout(WAIT, c.scan(ReceiverStream::new(rx)))
        .await
        .expect("Scan answers in time");
    match resp {
        Err(st) => t.status("scan", &st),
        Ok(r) => {
            let mut rx = r.into_inner();
            match tokio::time::timeout(WAIT, rx.message())
                .await
                .expect("opened in time")
            {
                Ok(Some(m)) => {
                    if let Some(scan_response::Kind::Opened(o)) = &m.kind {
                        // The in-order position goes on from what the session holds.
                        s.next_line = o.lines_received.min(s.lines);
                        s.pixels = 0;
                        t.ok("open");
                        s.stream = Some((tx, rx));
                    } else {
                        t.fault("open", format!("first response {m:?}"));
                    }
                }
                Ok(None) => t.ok("stream end before opened"),
                Err(st) => t.status("open", &st),
            }
        }
    }
}

async fn send(s: &mut Live, kind: scan_request::Kind) -> bool {
    match s.stream.as_ref() {
        Some((tx, _)) => tx
            .send(proto::ScanRequest { kind: Some(kind) })
            .await
            .is_ok(),
        None => false,
    }
}

async fn create(
    c: &mut LearnerClient<Channel>,
    rng: &mut ChaCha8Rng,
    t: &mut Tally,
) -> Option<Live> {
    let cfg = random_config(rng);
    match c
        .create_session(proto::CreateSessionRequest {
            config: Some(cfg.clone()),
            ..Default::default()
        })
        .await
    {
        Err(st) => {
            t.status("create", &st);
            None
        }
        Ok(r) => {
            t.ok("create");
            let r = r.into_inner();
            let filled = r.config.unwrap_or(cfg);
            let g = filled.grid.unwrap_or_default();
            Some(Live {
                id: r.session_id,
                token: r.token,
                ppl: g.pixels_per_line,
                lines: g.lines,
                env: Envelope::of(&filled),
                lagged: filled.pixel_dwell_s > 0.0 && filled.esc_tau_s > 0.0,
                stream: None,
                next_line: 0,
                pixels: 0,
                chunk_ff: false,
                served: None,
            })
        }
    }
}

/// One step of the mix on a random live session.
async fn step(
    c: &mut LearnerClient<Channel>,
    rng: &mut ChaCha8Rng,
    live: &mut Vec<Live>,
    t: &mut Tally,
) {
    if live.is_empty() || (live.len() < MAX_LIVE && rng.random_bool(0.12)) {
        if let Some(mut s) = create(c, rng, t).await {
            open(c, &mut s, t).await;
            live.push(s);
        }
        return;
    }
    let i = rng.random_range(0..live.len());
    for s in live.iter_mut() {
        check_envelope(c, s, t).await;
    }
    if live[i].stream.is_none() && rng.random_bool(0.8) {
        open(c, &mut live[i], t).await;
    }
    let s = &mut live[i];
    match rng.random_range(0..100) {
        // The next line in order (or the grid's last again once done).
        0..=21 => {
            let k = s.next_line.min(s.lines - 1);
            let l = valid_line(rng, s, k);
            s.next_line = (k + 1).min(s.lines);
            s.pixels = 0;
            if send(s, scan_request::Kind::Line(l)).await {
                read_answers(s, Awaits::Line(k), t).await;
            }
        }
        // A rescan of an older line.
        22..=29 => {
            let k = rng.random_range(0..s.next_line.max(1));
            let l = valid_line(rng, s, k);
            if send(s, scan_request::Kind::Line(l)).await {
                read_answers(s, Awaits::Line(k), t).await;
            }
        }
        30..=37 => {
            let l = wild_line(rng, s);
            let k = l.line_index;
            if send(s, scan_request::Kind::Line(l)).await {
                read_answers(s, Awaits::Line(k), t).await;
            }
        }
        // The next chunk of the line in progress.
        38..=61 => {
            if s.next_line >= s.lines {
                s.next_line = 0;
            }
            let chunk = next_chunk(rng, s);
            let k = chunk.line_index;
            let quiet = chunk.no_prediction;
            if send(s, scan_request::Kind::Pixels(chunk)).await {
                let awaits = if quiet {
                    Awaits::Nothing
                } else {
                    Awaits::Chunk(k)
                };
                read_answers(s, awaits, t).await;
            }
        }
        62..=69 => {
            let chunk = wild_chunk(rng, s);
            let k = chunk.line_index;
            if send(s, scan_request::Kind::Pixels(chunk)).await {
                read_answers(s, Awaits::Chunk(k), t).await;
            }
        }
        // A second open, or an empty request, on an open stream.
        70..=71 => {
            let sent = if rng.random() {
                let again = scan_request::Kind::Open(proto::OpenScan {
                    session_id: s.id.clone(),
                    token: s.token.clone(),
                });
                send(s, again).await
            } else {
                match s.stream.as_ref() {
                    Some((tx, _)) => tx.send(proto::ScanRequest { kind: None }).await.is_ok(),
                    None => false,
                }
            };
            if sent {
                read_answers(s, Awaits::Nothing, t).await;
            }
        }
        // Reconnect: the stream dropped mid-line and opened again.
        72..=79 => open(c, s, t).await,
        // The stream dropped, the session left alone for a while.
        80..=83 => s.stream = None,
        84..=88 => {
            let points = (0..rng.random_range(0..30))
                .map(|_| proto::Point {
                    x: if rng.random_bool(0.8) {
                        rng.random_range(-2.0..f64::from(s.ppl) + 2.0)
                    } else {
                        wild(rng)
                    },
                    y: if rng.random_bool(0.8) {
                        rng.random_range(-2.0..f64::from(s.lines) + 2.0)
                    } else {
                        wild(rng)
                    },
                })
                .collect();
            match c
                .predict(proto::PredictRequest {
                    session_id: s.id.clone(),
                    token: s.token.clone(),
                    points,
                })
                .await
            {
                Ok(p) => {
                    t.ok("predict");
                    let p = p.into_inner();
                    t.values("Predict", s.env, &p.mean, &p.variance);
                    widen(&mut s.served, &p.mean);
                }
                Err(st) => t.status("predict", &st),
            }
        }
        89..=93 => match common::get_session(c, s.id.clone(), s.token.clone()).await {
            Ok(_) => t.ok("get session"),
            Err(st) => t.status("get session", &st),
        },
        // Close, with its stream open or not; what the stream says after it is checked too.
        _ => {
            let r = c
                .close_session(proto::CloseSessionRequest {
                    session_id: s.id.clone(),
                    token: s.token.clone(),
                })
                .await;
            match &r {
                Ok(_) => t.ok("close"),
                Err(st) => t.status("close", &st),
            }
            let mut s = live.swap_remove(i);
            if s.stream.is_some() {
                // The stream ends, or answers a line with NOT_FOUND: either way, no INTERNAL.
                let l = valid_line(rng, &s, 0);
                if send(&mut s, scan_request::Kind::Line(l)).await {
                    read_answers(&mut s, Awaits::Line(0), t).await;
                }
            }
            // Calls on the closed session are NOT_FOUND.
            match common::get_session(c, s.id.clone(), s.token.clone()).await {
                Ok(_) if r.is_ok() => t.fault("closed session", "still answers".into()),
                Ok(_) => {}
                Err(st) => t.status("get closed session", &st),
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seeded_stateful_fuzz_serves_no_internal_error_and_no_value_outside_the_envelope() {
    let seed = env_or("SQDM_FUZZ_SEED", 0x5eed_0022);
    let steps = env_or("SQDM_FUZZ_STEPS", 2000);
    let srv = start().await;
    let mut c = LearnerClient::new(
        Channel::from_shared(format!("http://{}", srv.grpc_addr))
            .unwrap()
            .connect()
            .await
            .unwrap(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut t = Tally::default();
    let mut live = Vec::new();
    tokio::time::timeout(RUN_BOUND, async {
        for _ in 0..steps {
            step(&mut c, &mut rng, &mut live, &mut t).await;
        }
        // What is still in flight (refined predictions) is checked too.
        for s in &mut live {
            read_answers(s, Awaits::Nothing, &mut t).await;
        }
    })
    .await
    .unwrap_or_else(|_| panic!("the fuzz (seed {seed:#x}, {steps} steps) ran past {RUN_BOUND:?}"));
    eprintln!(
        "fuzz seed {seed:#x}, {steps} steps, {} served values; counts:",
        t.served_values
    );
    for (k, n) in &t.codes {
        eprintln!("  {k}: {n}");
    }
    let mut info = c
        .list_sessions(proto::ListSessionsRequest {})
        .await
        .expect("the server still answers");
    let listed = std::mem::take(&mut info.get_mut().sessions).len();
    assert_eq!(listed, live.len(), "the live sessions and no closed one");
    // The mix did what it is for: sessions, lines, chunks and refusals of each kind.
    let n = |k: &str| t.codes.get(k).copied().unwrap_or(0);
    assert!(n("create Ok") >= 20, "{:?}", t.codes);
    assert!(n("create InvalidArgument") >= 5, "{:?}", t.codes);
    assert!(n("prediction") >= 100, "{:?}", t.codes);
    assert!(n("pixel prediction") >= 50, "{:?}", t.codes);
    assert!(n("in-stream InvalidArgument") >= 20, "{:?}", t.codes);
    assert!(
        t.faults.is_empty(),
        "seed {seed:#x}: {:?}\nfirst faults:\n{}",
        t.fault_kinds,
        t.faults.join("\n")
    );
    srv.shutdown().await;
}

/// Sessions that are gone no longer count: a closed or evicted session frees its place under the
/// server's session limit and its key's quota, and leaves ListSessions and the `sqdm_sessions`
/// gauge; and a caller with a wrong token spends nothing of a session's rate budget (its calls
/// are refused before the budget is charged).
#[tokio::test]
async fn a_closed_or_evicted_session_is_not_counted_and_a_wrong_token_spends_nothing() {
    use sqdm_learner::auth::{RateLimit, Secret, SecurityConfig};
    let ttl = Duration::from_secs(600);
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        session_ttl: ttl,
        limits: Limits {
            max_sessions: 3,
            ..Limits::default()
        },
        security: SecurityConfig {
            api_keys: vec![Secret::new("k1")],
            max_sessions_per_key: 2,
            // Slow refill: the test's own pace cannot refill a bucket in time to matter.
            session_rate: Some(RateLimit {
                per_second: 0.01,
                burst: 3,
            }),
            key_rate: None,
        },
        unready_grace: Duration::ZERO,
        ..ServeConfig::loopback()
    })
    .await
    .expect("the server starts");
    let mut c = LearnerClient::new(
        Channel::from_shared(format!("http://{}", srv.grpc_addr))
            .unwrap()
            .connect()
            .await
            .unwrap(),
    );
    fn keyed<T>(msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        r.metadata_mut()
            .insert("authorization", "Bearer k1".parse().unwrap());
        r
    }
    let config = || proto::SessionConfig {
        grid: common::grid(8, 4),
        ..Default::default()
    };
    let create = async |c: &mut LearnerClient<Channel>| {
        c.create_session(keyed(proto::CreateSessionRequest {
            config: Some(config()),
            ..Default::default()
        }))
        .await
        .map(|r| {
            let r = r.into_inner();
            (r.session_id, r.token)
        })
    };
    let live = async |c: &mut LearnerClient<Channel>| {
        let listed = c
            .list_sessions(keyed(proto::ListSessionsRequest {}))
            .await
            .unwrap()
            .into_inner()
            .sessions
            .len();
        let text = srv.service().metrics().render();
        let gauge = text
            .lines()
            .find_map(|l| l.strip_prefix("sqdm_sessions "))
            .and_then(|v| v.trim().parse::<f64>().ok());
        (listed, gauge)
    };
    // The key's quota of 2.
    let (a, ta) = create(&mut c).await.unwrap();
    let (b, tb) = create(&mut c).await.unwrap();
    let e = create(&mut c).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert_eq!(live(&mut c).await, (2, Some(2.0)));
    // Closed: b's place is free again, and b is gone from the list and the gauge.
    c.close_session(proto::CloseSessionRequest {
        session_id: b.clone(),
        token: tb.clone(),
    })
    .await
    .unwrap();
    assert_eq!(live(&mut c).await, (1, Some(1.0)));
    let (d, td) = create(&mut c).await.unwrap();
    assert_eq!(live(&mut c).await, (2, Some(2.0)));
    // Evicted (the eviction judged at a time past the TTL): both places free again.
    let evicted = srv
        .service()
        .evict_idle(tokio::time::Instant::now() + ttl + Duration::from_secs(1));
    assert_eq!(evicted, 2);
    assert_eq!(live(&mut c).await, (0, Some(0.0)));
    for (id, tok) in [(&a, &ta), (&d, &td)] {
        let e = common::get_session(&mut c, id.clone(), tok.clone())
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{e:?}");
    }
    let (s, ts) = create(&mut c).await.unwrap();
    create(&mut c).await.unwrap();
    assert_eq!(live(&mut c).await, (2, Some(2.0)));
    // A wrong token: refused each time, and the session's burst of 3 is still whole.
    for _ in 0..10 {
        let e = common::get_session(&mut c, s.clone(), "0".repeat(64))
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    }
    for k in 0..3 {
        common::get_session(&mut c, s.clone(), ts.clone())
            .await
            .unwrap_or_else(|e| panic!("call {k} of the burst: {e:?}"));
    }
    // The budget is real: the 4th is over it.
    let e = common::get_session(&mut c, s.clone(), ts.clone())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    srv.shutdown().await;
}

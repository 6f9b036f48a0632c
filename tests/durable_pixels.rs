//! Durable pixels: a scan streamed pixel by pixel survives a SIGKILL of the real binary (on its
//! `--data-dir`) and a dropped connection in the middle of a line. The client
//! (`sqdm_learner_client::ScanStream`) keeps the chunks of the line in progress and, after
//! re-opening, resends what `ScanOpened` says the server lacks. Checked: every pixel the server
//! acknowledged before the fault is held afterwards, and every answer after the fault (pixel
//! predictions of the rest of the line and the next, provisional predictions, `Predict`) equals
//! the uninterrupted run's within 1e-9 (optimize = false and fixed initial hyperparameters make
//! both runs deterministic).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

mod common;

use sqdm_learner::proto;
use sqdm_learner::server::{self, ServeConfig};
use sqdm_learner_client::{
    self as client, LearnerSession, ReconnectPolicy, ScanEvent, ScanStream, scan_line,
};

const PPL: u32 = 16;
const LINES: u32 = 9;
/// Lines 0-1 go as `line`s (the first model), the rest in chunks.
const FIRST_CHUNKED: u32 = 2;
/// The line in progress at the fault.
const FAULT_LINE: u32 = 5;
/// Chunks of the fault line acknowledged before the fault.
const ACKED_CHUNKS: usize = 4;
const WAIT: Duration = Duration::from_secs(30);
const TOL: f64 = 1e-9;

fn surface(x: f64, y: f64) -> f64 {
    -1.0 + 0.003 * y + 0.3 * (-((x - 6.0).powi(2) + (y - 3.0).powi(2)) / 30.0).exp()
        - 0.2 * (-((x - 12.0).powi(2) + (y - 6.0).powi(2)) / 20.0).exp()
}

fn values(k: u32) -> Vec<f64> {
    (0..PPL)
        .map(|i| surface(f64::from(i), f64::from(k)))
        .collect()
}

fn config(method: proto::Method) -> proto::SessionConfig {
    proto::SessionConfig {
        grid: common::grid(PPL, LINES),
        dip: proto::Dip::VMinus as i32,
        method: method as i32,
        active_lines: 3,
        initial: Some(proto::Hyperparameters {
            length_scales: vec![4.0, 4.0],
            signal_std: 0.3,
            noise_std: 0.01,
            mean: -1.0,
        }),
        optimize: Some(false),
        kernel: proto::KernelForm::Ard as i32,
        // The GP's mean is the provisional prediction: SELECT's scores are not stored (a
        // restart scores afresh), and its choice is not the pixel model's.
        feedforward: proto::FeedforwardPolicy::Gp as i32,
        seed: 7,
        ..Default::default()
    }
}

/// The chunks of a line: 1, 2, 3, 1, 2, 3, ... pixels; pixel 4 invalid.
fn chunks(k: u32) -> Vec<proto::ScanPixels> {
    let v = values(k);
    let (mut out, mut i, mut size) = (Vec::new(), 0usize, 1usize);
    while i < PPL as usize {
        let end = (i + size).min(PPL as usize);
        out.push(proto::ScanPixels {
            line_index: k,
            first_pixel: i as u32,
            values: v[i..end].to_vec(),
            valid: (i..end).map(|p| p != 4).collect(),
            budget_seconds: 1.0,
            ..Default::default()
        });
        i = end;
        size = size % 3 + 1;
    }
    out
}

fn end_of(c: &proto::ScanPixels) -> u32 {
    c.first_pixel + c.values.len() as u32
}

/// Where the model is compared after the scan.
fn probe() -> Vec<proto::Point> {
    (0..10)
        .map(|i| proto::Point {
            x: 0.5 + 1.5 * f64::from(i),
            y: 0.3 + 0.9 * f64::from(i),
        })
        .collect()
}

/// What a run saw: every pixel prediction by (line, first pixel), every provisional prediction
/// by its source line, and `Predict` at the probe after the scan.
#[derive(Default)]
struct Seen {
    pixels: BTreeMap<(u32, u32), proto::PixelPrediction>,
    provisional: BTreeMap<u32, proto::LinePrediction>,
    end: Option<proto::PredictResponse>,
}

/// Reads events until the pixel prediction of `line` at `first_pixel` (and, if `completes`,
/// then the line's provisional prediction), recording them; a rejection fails the test.
async fn expect(s: &mut ScanStream, seen: &mut Seen, line: u32, first_pixel: u32, completes: bool) {
    let deadline = Instant::now() + WAIT;
    let mut got_pixels = false;
    loop {
        let ev = s
            .next_event(deadline)
            .await
            .expect("the stream stays up")
            .unwrap_or_else(|| panic!("line {line} pixel {first_pixel}: no answer in time"));
        match ev {
            ScanEvent::Pixels(p) => {
                let key = (p.line_index, p.first_pixel);
                seen.pixels.insert(key, p);
                got_pixels |= key == (line, first_pixel);
            }
            ScanEvent::Prediction(p) if p.kind == proto::PredictionKind::Provisional as i32 => {
                let done = p.source_line == line;
                seen.provisional.insert(p.source_line, p);
                if done && got_pixels {
                    return;
                }
            }
            ScanEvent::Error(e) => panic!("line {line}: {e:?}"),
            _ => {}
        }
        if got_pixels && !completes {
            return;
        }
    }
}

/// Sends chunk `c` and waits for its answers.
async fn chunk(s: &mut ScanStream, seen: &mut Seen, c: proto::ScanPixels) {
    let (line, end) = (c.line_index, end_of(&c));
    s.send_pixels(c).await.unwrap();
    expect(s, seen, line, end, end == PPL).await;
}

/// Lines 0-1 as `line`s, then lines `FIRST_CHUNKED..upto` in chunks, each answer awaited.
async fn scan_lines(s: &mut ScanStream, seen: &mut Seen, upto: u32) -> Vec<proto::ScanLine> {
    let mut sent = Vec::new();
    for k in 0..FIRST_CHUNKED {
        let l = scan_line(k, values(k), 1.0);
        s.send_line(l.clone()).await.unwrap();
        sent.push(l);
        let p = s
            .next_prediction(k + 1, Instant::now() + WAIT)
            .await
            .unwrap()
            .expect("a prediction");
        seen.provisional.insert(k, p);
    }
    for k in FIRST_CHUNKED..upto {
        for c in chunks(k) {
            chunk(s, seen, c).await;
        }
    }
    sent
}

/// The rest of the scan after the fault: the fault line from chunk `from`, the lines after it
/// (the last one gets no provisional prediction: nothing beyond the grid), then `Predict`.
async fn finish(s: &mut ScanStream, seen: &mut Seen, from: usize, predict: Predictor) {
    for c in chunks(FAULT_LINE).into_iter().skip(from) {
        chunk(s, seen, c).await;
    }
    for k in FAULT_LINE + 1..LINES - 1 {
        for c in chunks(k) {
            chunk(s, seen, c).await;
        }
    }
    let last = chunks(LINES - 1);
    let n = last.len();
    for (i, c) in last.into_iter().enumerate() {
        let (line, end) = (c.line_index, end_of(&c));
        s.send_pixels(c).await.unwrap();
        if i + 1 < n {
            expect(s, seen, line, end, false).await;
        }
    }
    seen.end = Some(predict.until_all_lines().await);
}

/// A second client of the session, for GetSession and `Predict`.
struct Predictor {
    client: sqdm_learner::proto::learner_client::LearnerClient<tonic::transport::Channel>,
    id: String,
    token: String,
}

impl Predictor {
    /// `Predict` at the probe once the session holds every line.
    async fn until_all_lines(mut self) -> proto::PredictResponse {
        let t0 = Instant::now();
        while common::get_session(&mut self.client, &self.id, &self.token)
            .await
            .unwrap()
            .lines_received
            < LINES
        {
            assert!(t0.elapsed() < WAIT, "the last line never arrived");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        self.client
            .predict(proto::PredictRequest {
                session_id: self.id.clone(),
                token: self.token.clone(),
                points: probe(),
            })
            .await
            .unwrap()
            .into_inner()
    }
}

async fn predictor(url: &str, s: &ScanStream) -> Predictor {
    Predictor {
        client: client::connect(url).await.unwrap(),
        id: s.handle().session_id.clone(),
        token: s.handle().token.clone(),
    }
}

/// The uninterrupted run, in process.
async fn reference(method: proto::Method) -> Seen {
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        ..ServeConfig::loopback()
    })
    .await
    .unwrap();
    let url = format!("http://{}", srv.grpc_addr);
    let session = LearnerSession::create(client::connect(&url).await.unwrap(), config(method))
        .await
        .unwrap();
    let mut s = session.open().await.unwrap();
    let mut seen = Seen::default();
    scan_lines(&mut s, &mut seen, FAULT_LINE).await;
    let p = predictor(&url, &s).await;
    finish(&mut s, &mut seen, 0, p).await;
    drop(s);
    session.close().await.unwrap();
    srv.shutdown().await;
    seen
}

fn worst_pixel_gap(a: &proto::PixelPrediction, b: &proto::PixelPrediction) -> f64 {
    assert_eq!(a.points_used, b.points_used, "window sizes differ");
    let all = |p: &proto::PixelPrediction| {
        [
            &p.current_mean,
            &p.current_variance,
            &p.next_mean,
            &p.next_variance,
        ]
        .into_iter()
        .flatten()
        .copied()
        .collect::<Vec<f64>>()
    };
    let (x, y) = (all(a), all(b));
    assert_eq!(x.len(), y.len());
    x.iter()
        .zip(&y)
        .map(|(p, q)| (p - q).abs())
        .fold((a.noise_variance - b.noise_variance).abs(), f64::max)
}

/// Every answer `run` got at or after (`FAULT_LINE`, `from_pixel`) equals the reference's, and
/// so does `Predict` after the scan; returns how many pixel predictions were compared.
fn assert_same_after_fault(what: &str, reference: &Seen, run: &Seen, from_pixel: u32) -> usize {
    let mut compared = 0;
    let mut worst = 0.0f64;
    for (key, p) in run.pixels.range((FAULT_LINE, from_pixel)..) {
        let r = reference
            .pixels
            .get(key)
            .unwrap_or_else(|| panic!("{what}: the reference has no answer at {key:?}"));
        worst = worst.max(worst_pixel_gap(p, r));
        compared += 1;
    }
    for (k, p) in run.provisional.range(FAULT_LINE..) {
        let r = &reference.provisional[k];
        for (a, b) in p
            .mean
            .iter()
            .zip(&r.mean)
            .chain(p.variance.iter().zip(&r.variance))
        {
            worst = worst.max((a - b).abs());
        }
    }
    let (a, b) = (run.end.as_ref().unwrap(), reference.end.as_ref().unwrap());
    for (x, y) in a
        .mean
        .iter()
        .zip(&b.mean)
        .chain(a.variance.iter().zip(&b.variance))
    {
        worst = worst.max((x - y).abs());
    }
    assert!(worst <= TOL, "{what}: {worst:e} from the uninterrupted run");
    assert_eq!(
        run.provisional.range(FAULT_LINE..).count(),
        (LINES - 1 - FAULT_LINE) as usize,
        "{what}: a provisional prediction per line after the fault"
    );
    compared
}

/// The real binary on `data_dir` (on `addr` again after a restart, else a port of its choosing).
async fn start(addr: Option<SocketAddr>, data_dir: &Path) -> (tokio::process::Child, SocketAddr) {
    common::start_binary(addr, data_dir, &[]).await
}

async fn sigkill_mid_line(method: proto::Method, name: &str) {
    let reference = reference(method).await;
    let dir = std::env::temp_dir().join(format!("sqdm-durable-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (mut child, addr) = start(None, &dir).await;
    let url = format!("http://{addr}");
    let session = LearnerSession::create(client::connect(&url).await.unwrap(), config(method))
        .await
        .unwrap();
    let mut s = session.open().await.unwrap();
    assert_eq!(s.opened().pixels_per_line, PPL);
    let mut seen = Seen::default();
    let sent = scan_lines(&mut s, &mut seen, FAULT_LINE).await;
    let fault = chunks(FAULT_LINE);
    for c in fault.iter().take(ACKED_CHUNKS) {
        chunk(&mut s, &mut seen, c.clone()).await;
    }
    let acked = end_of(&fault[ACKED_CHUNKS - 1]);
    assert!(seen.pixels.contains_key(&(FAULT_LINE, acked)));
    // One more chunk in flight, and SIGKILL at once.
    s.send_pixels(fault[ACKED_CHUNKS].clone()).await.unwrap();
    let pid = child.id().expect("running") as libc::pid_t;
    // SAFETY: kill(2) on our own child's PID.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    assert!(!child.wait().await.unwrap().success());

    let (mut child, _) = start(Some(addr), &dir).await;
    let opened = s.resume(&ReconnectPolicy::default(), &sent).await.unwrap();
    // The lines completed by chunks were acknowledged, so stored; the line in progress was not.
    assert_eq!(opened.lines_received, FAULT_LINE);
    assert_eq!(
        (opened.line_in_progress, opened.pixels_received),
        (-1, 0),
        "a restarted server holds none of the line in progress"
    );
    // The resend is one chunk from pixel 0 through the chunk in flight: its answer.
    let resent_to = end_of(&fault[ACKED_CHUNKS]);
    let mut after = Seen::default();
    expect(&mut s, &mut after, FAULT_LINE, resent_to, false).await;
    // No acknowledged pixel lost: a second reconnection (no restart) finds them all held.
    let again = s.resume(&ReconnectPolicy::default(), &[]).await.unwrap();
    assert_eq!(
        (again.line_in_progress, again.pixels_received),
        (FAULT_LINE as i32, resent_to)
    );
    assert!(resent_to > acked);
    let p = predictor(&url, &s).await;
    finish(&mut s, &mut after, ACKED_CHUNKS + 1, p).await;
    let compared = assert_same_after_fault(name, &reference, &after, resent_to);
    assert!(compared >= 10, "{compared} pixel predictions compared");
    drop(s);
    session.close().await.unwrap();
    child.start_kill().unwrap();
    let _ = child.wait().await;
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn sigkill_mid_line_loses_no_acknowledged_pixel_and_fitc_predicts_as_uninterrupted() {
    sigkill_mid_line(proto::Method::Fitc, "fitc").await;
}

#[tokio::test]
async fn sigkill_mid_line_loses_no_acknowledged_pixel_and_sod_predicts_as_uninterrupted() {
    sigkill_mid_line(proto::Method::SodSlidingWindow, "sod").await;
}

/// The connection drops with chunks in flight (the client re-opens without reading their
/// answers): the server kept the line in progress, `ScanOpened` says how much of it, and the
/// client resends only the rest. A chunk the old stream still carried after the new `open`
/// would be refused there, so the two cannot interleave.
#[tokio::test]
async fn a_reconnection_mid_line_resends_only_the_pixels_the_server_lacks() {
    let method = proto::Method::Fitc;
    let reference = reference(method).await;
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        ..ServeConfig::loopback()
    })
    .await
    .unwrap();
    let url = format!("http://{}", srv.grpc_addr);
    let session = LearnerSession::create(client::connect(&url).await.unwrap(), config(method))
        .await
        .unwrap();
    let mut s = session.open().await.unwrap();
    let mut seen = Seen::default();
    let sent = scan_lines(&mut s, &mut seen, FAULT_LINE).await;
    let fault = chunks(FAULT_LINE);
    for c in fault.iter().take(ACKED_CHUNKS) {
        chunk(&mut s, &mut seen, c.clone()).await;
    }
    let acked = end_of(&fault[ACKED_CHUNKS - 1]);
    // Three chunks in flight, unanswered, then the stream is dropped and re-opened.
    for c in &fault[ACKED_CHUNKS..ACKED_CHUNKS + 3] {
        s.send_pixels(c.clone()).await.unwrap();
    }
    let in_flight_end = end_of(&fault[ACKED_CHUNKS + 2]);
    let opened = s.resume(&ReconnectPolicy::default(), &sent).await.unwrap();
    assert_eq!(opened.line_in_progress, FAULT_LINE as i32);
    let held = opened.pixels_received;
    assert!(
        (acked..=in_flight_end).contains(&held),
        "{acked} pixels acknowledged, {in_flight_end} sent, {held} held"
    );
    let mut after = Seen::default();
    if held < in_flight_end {
        // The rest as one chunk: one answer, at the end of what was sent.
        expect(&mut s, &mut after, FAULT_LINE, in_flight_end, false).await;
    }
    let again = s.resume(&ReconnectPolicy::default(), &[]).await.unwrap();
    assert_eq!(
        (again.line_in_progress, again.pixels_received),
        (FAULT_LINE as i32, in_flight_end),
        "every pixel sent is held, none twice"
    );
    let p = predictor(&url, &s).await;
    finish(&mut s, &mut after, ACKED_CHUNKS + 3, p).await;
    let from = if held < in_flight_end {
        in_flight_end
    } else {
        in_flight_end + 1
    };
    let compared = assert_same_after_fault("reconnection", &reference, &after, from);
    assert!(compared >= 10, "{compared} pixel predictions compared");
    drop(s);
    session.close().await.unwrap();
    srv.shutdown().await;
}

/// A chunk on a stream that a later `open` superseded is refused and ends that stream: the new
/// stream's `pixels_received` stays true, and its resend cannot overlap a late old chunk.
#[tokio::test]
async fn a_chunk_on_a_superseded_stream_is_refused_and_ends_it() {
    use sqdm_learner::proto::{scan_request, scan_response};
    let srv = server::start(ServeConfig {
        fit_threads: 1,
        ..ServeConfig::loopback()
    })
    .await
    .unwrap();
    let url = format!("http://{}", srv.grpc_addr);
    let session = LearnerSession::create(
        client::connect(&url).await.unwrap(),
        config(proto::Method::Fitc),
    )
    .await
    .unwrap();
    let mut s = session.open().await.unwrap();
    let mut seen = Seen::default();
    scan_lines(&mut s, &mut seen, FIRST_CHUNKED).await;
    let mut c = client::connect(&url).await.unwrap();
    let (old_tx, mut old_rx, _) = common::open_scan(&mut c, session.id(), session.token(), WAIT)
        .await
        .unwrap();
    let pixels = |c: proto::ScanPixels| proto::ScanRequest {
        kind: Some(scan_request::Kind::Pixels(c)),
    };
    let line = chunks(FIRST_CHUNKED);
    old_tx.send(pixels(line[0].clone())).await.unwrap();
    let answer = tokio::time::timeout(WAIT, old_rx.message())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(
        matches!(answer.kind, Some(scan_response::Kind::PixelPrediction(_))),
        "{answer:?}"
    );
    // A second stream opens the session: it reports the pixel the first one delivered.
    let (new_tx, mut new_rx, opened) =
        common::open_scan(&mut c, session.id(), session.token(), WAIT)
            .await
            .unwrap();
    assert_eq!(
        (
            opened.line_in_progress,
            opened.pixels_received,
            opened.pixels_per_line
        ),
        (FIRST_CHUNKED as i32, 1, PPL)
    );
    // The old stream's next chunk is refused and the old stream ends with FAILED_PRECONDITION.
    old_tx.send(pixels(line[1].clone())).await.unwrap();
    let end = tokio::time::timeout(WAIT, old_rx.message()).await.unwrap();
    let status = end.expect_err("the superseded stream ends with a status");
    assert_eq!(status.code(), tonic::Code::FailedPrecondition, "{status:?}");
    assert!(status.message().contains("superseded"), "{status:?}");
    // Nothing of it was stored: the new stream goes on from pixel 1.
    new_tx.send(pixels(line[1].clone())).await.unwrap();
    let m = tokio::time::timeout(WAIT, new_rx.message())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    match m.kind {
        Some(scan_response::Kind::PixelPrediction(p)) => {
            assert_eq!(
                (p.line_index, p.first_pixel),
                (FIRST_CHUNKED, end_of(&line[1]))
            );
        }
        other => panic!("{other:?}"),
    }
    srv.shutdown().await;
}

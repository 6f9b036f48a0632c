//! Durable pixels, without a network: what a client resends after a reconnection (the pixels
//! from `pixels_received`, as one chunk) or after a restart of the server (the line in progress
//! from pixel 0, on a session restored from its stored lines) leaves the pixel model as an
//! uninterrupted session's, within 1e-9.

use std::time::Instant;

use super::*;
use crate::gp::types::Method;

const PPL: u32 = 12;
const LINES: u32 = 9;
/// The line in progress at the fault, and the pixels of it received.
const FAULT_LINE: u32 = 5;
const FAULT_PIXEL: usize = 7;
const TOL: f64 = 1e-9;

fn surface(k: u32, i: u32) -> f64 {
    (0.5 * f64::from(i)).sin() + 0.2 * f64::from(k) + 0.05 * (0.7 * f64::from(k * i)).cos()
}

fn values(k: u32) -> Vec<f64> {
    (0..PPL).map(|i| surface(k, i)).collect()
}

#[derive(Clone, Copy, Debug)]
enum Variant {
    /// FITC with learned inducing inputs (they slide with the window: a refactor per line).
    Fitc,
    /// FITC at fixed inducing inputs (the window only slides: rank-one updates all along).
    FitcFixed,
    Ssgpr,
    Sod,
}

fn config(v: Variant) -> SessionConfig {
    let mut c = super::tests::config(PPL, LINES);
    // The guard's fallback variance comes from selector scores a restart does not keep: these
    // tests compare the model itself.
    super::tests::unguarded(&mut c);
    c.optimize = Some(false);
    c.active_lines = 3;
    // The GP's mean is the provisional prediction: SELECT's scores are not stored (a restart
    // scores afresh, as for line-wise scans), and its choice is not the pixel model's.
    c.feedforward = Some(FeedforwardPolicy::Gp);
    c.method = Some(match v {
        Variant::Fitc | Variant::FitcFixed => Method::Fitc,
        Variant::Ssgpr => Method::Ssgpr,
        Variant::Sod => Method::SodSlidingWindow,
    });
    if let Variant::FitcFixed = v {
        c.inducing_inputs = (0..10)
            .map(|i| (10.0 + 1.3 * f64::from(i), -5.0 + 2.0 * f64::from(i)))
            .collect();
    }
    c
}

fn spec(v: Variant) -> SessionSpec {
    SessionSpec::new(Some(&config(v)), &SessionDefaults::default()).unwrap()
}

/// Pixels `from..to` of line `k`; a rescan measures the line `shift` V higher.
fn chunk(k: u32, from: usize, to: usize, shift: f64) -> PixelsInput {
    let v = values(k);
    PixelsInput {
        line_index: k,
        first_pixel: from as u32,
        values: v[from..to].iter().map(|x| x + shift).collect(),
        // One invalid pixel a line: the mask travels with the resend.
        valid: (from..to).map(|p| p != 4).collect(),
        ..Default::default()
    }
}

/// The session's side of a scan: lines 0-1 as `line`s, then every line in chunks of 1-3
/// pixels, the completed ones committed (what a store holds).
struct Scan {
    s: Session,
    stored: Vec<ScanLine>,
}

impl Scan {
    fn new(v: Variant) -> Self {
        Self {
            s: Session::new(spec(v)).unwrap(),
            stored: Vec::new(),
        }
    }

    /// A session restored from `a`'s store (its lines, its model) as a restarted server does.
    fn restored(v: Variant, a: &Scan) -> Self {
        let mut s =
            Session::restore(spec(v), a.stored.clone(), a.s.hyperparameters().cloned()).unwrap();
        s.resume(a.s.model_version(), a.s.points_anchor()).unwrap();
        assert_eq!(
            s.line_in_progress(),
            None,
            "the line in progress is not stored"
        );
        Self {
            s,
            stored: a.stored.clone(),
        }
    }

    fn line(&mut self, l: LineInput) {
        let l = self
            .s
            .validate_line(l, &SessionDefaults::default())
            .unwrap();
        self.stored.push(l.clone());
        self.s.accept_line(l, Instant::now());
    }

    /// A chunk's prediction; a completed line goes on to the line path.
    fn chunk(&mut self, c: PixelsInput) -> PixelPrediction {
        let out = self
            .s
            .accept_pixels(c, Instant::now(), &SessionDefaults::default())
            .unwrap();
        if let Some(l) = out.completed {
            self.line(l);
        }
        out.prediction.unwrap().unwrap()
    }

    /// Line `k` from pixel `from` to `to` in chunks of 1, 2, 3, 1, ... pixels: their
    /// predictions.
    fn chunks(&mut self, k: u32, from: usize, to: usize, shift: f64) -> Vec<PixelPrediction> {
        let (mut i, mut size, mut out) = (from, 1, Vec::new());
        while i < to {
            let end = (i + size).min(to);
            out.push(self.chunk(chunk(k, i, end, shift)));
            i = end;
            size = size % 3 + 1;
        }
        out
    }

    /// Lines 0-1 as `line`s, lines 2..`whole` in chunks.
    fn lines(v: Variant, whole: u32) -> Self {
        let mut s = Self::new(v);
        for k in 0..2 {
            s.line(LineInput {
                index: k,
                values: values(k),
                ..Default::default()
            });
        }
        for k in 2..whole {
            s.chunks(k, 0, PPL as usize, 0.0);
        }
        s
    }
}

/// The largest difference between two answers to the same pixels.
fn gap(a: &PixelPrediction, b: &PixelPrediction) -> f64 {
    assert_eq!(
        (a.line_index, a.first_pixel, a.next_line),
        (b.line_index, b.first_pixel, b.next_line)
    );
    assert_eq!(a.points_used, b.points_used);
    let all = |p: &PixelPrediction| {
        p.current_mean
            .iter()
            .chain(&p.current_variance)
            .chain(&p.next_mean)
            .chain(&p.next_variance)
            .copied()
            .collect::<Vec<f64>>()
    };
    let (x, y) = (all(a), all(b));
    assert_eq!(x.len(), y.len());
    x.iter()
        .zip(&y)
        .map(|(p, q)| {
            assert!(p.is_finite() && q.is_finite());
            (p - q).abs()
        })
        .fold((a.noise_variance - b.noise_variance).abs(), f64::max)
}

/// After the fault both sessions take the same chunks: the rest of line `k` from `from`
/// (`shift` V higher), then the next line; the worst gap between their pixel predictions and
/// between their provisional predictions of the line after each.
fn carry_on(a: &mut Scan, b: &mut Scan, k: u32, from: usize, shift: f64) -> f64 {
    let mut worst = 0.0f64;
    for (k, from, shift) in [(k, from, shift), (k + 1, 0, 0.0)] {
        let pa = a.chunks(k, from, PPL as usize, shift);
        let pb = b.chunks(k, from, PPL as usize, shift);
        assert_eq!(pa.len(), pb.len());
        for (x, y) in pa.iter().zip(&pb) {
            worst = worst.max(gap(x, y));
        }
        let (la, lb) = (
            a.s.last_prediction().unwrap(),
            b.s.last_prediction().unwrap(),
        );
        assert_eq!((la.target_line, lb.target_line), (k + 1, k + 1));
        for (x, y) in la
            .mean
            .iter()
            .zip(&lb.mean)
            .chain(la.variance.iter().zip(&lb.variance))
        {
            worst = worst.max((x - y).abs());
        }
    }
    worst
}

const VARIANTS: [Variant; 4] = [
    Variant::Fitc,
    Variant::FitcFixed,
    Variant::Ssgpr,
    Variant::Sod,
];

/// A dropped connection: the session keeps the line in progress (3 pixels of it had arrived);
/// the client resends the pixels it sent after `pixels_received` as one chunk. Coalesced, they
/// leave the model as the chunks did.
#[test]
fn pixels_resent_as_one_chunk_after_a_reconnection_leave_the_model_as_uninterrupted() {
    for v in VARIANTS {
        let mut a = Scan::lines(v, FAULT_LINE);
        let want = a.chunks(FAULT_LINE, 0, FAULT_PIXEL, 0.0).pop().unwrap();
        let mut b = Scan::lines(v, FAULT_LINE);
        b.chunks(FAULT_LINE, 0, 3, 0.0);
        assert_eq!(b.s.line_in_progress(), Some((FAULT_LINE, 3)));
        let got = b.chunk(chunk(FAULT_LINE, 3, FAULT_PIXEL, 0.0));
        let mut worst = gap(&want, &got);
        worst = worst.max(carry_on(&mut a, &mut b, FAULT_LINE, FAULT_PIXEL, 0.0));
        eprintln!("{v:?}: reconnection vs uninterrupted: {worst:e}");
        assert!(
            worst < TOL,
            "{v:?}: reconnection vs uninterrupted: {worst:e}"
        );
    }
}

/// A restart: the restored session holds the committed lines and none of the line in
/// progress; the client resends it from pixel 0. The pixel model, built afresh on the window,
/// answers as the uninterrupted session's incrementally updated one, and so does everything
/// after it.
#[test]
fn a_restored_session_given_the_line_in_progress_again_predicts_as_uninterrupted() {
    for v in VARIANTS {
        let mut a = Scan::lines(v, FAULT_LINE);
        let want = a.chunks(FAULT_LINE, 0, FAULT_PIXEL, 0.0).pop().unwrap();
        let mut b = Scan::restored(v, &a);
        let got = b.chunk(chunk(FAULT_LINE, 0, FAULT_PIXEL, 0.0));
        assert_eq!(
            b.s.line_in_progress(),
            Some((FAULT_LINE, FAULT_PIXEL as u32))
        );
        let mut worst = gap(&want, &got);
        worst = worst.max(carry_on(&mut a, &mut b, FAULT_LINE, FAULT_PIXEL, 0.0));
        eprintln!("{v:?}: restart vs uninterrupted: {worst:e}");
        assert!(worst < TOL, "{v:?}: restart vs uninterrupted: {worst:e}");
    }
}

/// A rescan in progress at the restart: the restored session holds the line's old version; the
/// resent pixels start the rescan again (its old pixels leave the window) and the model goes on
/// as the uninterrupted one.
#[test]
fn a_rescan_in_progress_resent_after_a_restart_predicts_as_uninterrupted() {
    for v in VARIANTS {
        let k = FAULT_LINE - 1;
        let mut a = Scan::lines(v, FAULT_LINE);
        let want = a.chunks(k, 0, FAULT_PIXEL, 0.03).pop().unwrap();
        let mut b = Scan::restored(v, &a);
        let got = b.chunk(chunk(k, 0, FAULT_PIXEL, 0.03));
        let mut worst = gap(&want, &got);
        worst = worst.max(carry_on(&mut a, &mut b, k, FAULT_PIXEL, 0.03));
        eprintln!("{v:?}: rescan after restart vs uninterrupted: {worst:e}");
        assert!(
            worst < TOL,
            "{v:?}: rescan after restart vs uninterrupted: {worst:e}"
        );
    }
}

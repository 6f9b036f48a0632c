//! The session's rules, without a network: one file per part.

mod budget;
mod esc;
mod evolving;
mod fit;
mod guard;
mod line;
mod machine;
mod pixels;
mod spec;

use std::time::Instant;

use super::*;
use crate::gp::GpError;
use crate::gp::model;
use crate::gp::prior::Prior;
use crate::gp::types::{KernelForm, Method};

pub(crate) fn config(ppl: u32, lines: u32) -> SessionConfig {
    SessionConfig {
        grid: Some(Grid {
            pixels_per_line: ppl,
            lines,
            pitch_x: 1.0,
            pitch_y: 2.0,
            origin_x: 10.0,
            origin_y: -5.0,
        }),
        ..Default::default()
    }
}

/// Bounds wide enough that the guard on served values never replaces a prediction: for the
/// tests of the model's own arithmetic (the guard has tests of its own).
pub(crate) fn unguarded(c: &mut SessionConfig) {
    c.bias_min_v = -100.0;
    c.bias_max_v = 100.0;
    c.max_step_v = 200.0;
}

pub(super) fn spec(cfg: &SessionConfig) -> Result<SessionSpec, SessionError> {
    SessionSpec::new(Some(cfg), &SessionDefaults::default())
}

pub(super) fn err_msg(r: Result<SessionSpec, SessionError>) -> String {
    match r {
        Err(SessionError::Invalid(m)) => m,
        other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
    }
}

pub(super) fn session(ppl: u32, lines: u32) -> Session {
    Session::new(spec(&config(ppl, lines)).unwrap()).unwrap()
}

pub(super) fn line(index: u32, values: Vec<f64>) -> LineInput {
    LineInput {
        index,
        values,
        valid: Vec::new(),
        budget_seconds: 0.0,
        feedforward: Vec::new(),
        pixel_dwell_s: 0.0,
    }
}

pub(super) fn accept(
    s: &mut Session,
    index: u32,
    values: Vec<f64>,
    valid: Vec<bool>,
) -> LineOutcome {
    let mut l = line(index, values);
    l.valid = valid;
    let l = s.validate_line(l, &SessionDefaults::default()).unwrap();
    s.accept_line(l, Instant::now())
}

/// The refined prediction a fit gave.
pub(super) fn refined(out: FitOutcome) -> LinePrediction {
    match out {
        FitOutcome::Fitted(Some(p)) => p,
        other => panic!("expected a refined prediction, got {other:?}"),
    }
}

pub(super) fn wave(k: u32, n: u32) -> Vec<f64> {
    (0..n)
        .map(|i| (0.5 * f64::from(i)).sin() + 0.2 * f64::from(k))
        .collect()
}

pub(super) fn predicted(out: LineOutcome) -> LinePrediction {
    match out {
        LineOutcome::Predicted(p) => p,
        other => panic!("expected a prediction, got {other:?}"),
    }
}

pub(super) fn chunk(line_index: u32, first_pixel: u32, values: Vec<f64>) -> PixelsInput {
    PixelsInput {
        line_index,
        first_pixel,
        values,
        ..Default::default()
    }
}

pub(super) fn pixels(s: &mut Session, c: PixelsInput) -> Result<PixelsOutcome, SessionError> {
    s.accept_pixels(c, Instant::now(), &SessionDefaults::default())
}

/// A fresh conditioning of the session's method at its hyperparameters on the last `cap` valid
/// pixels of `measured` (position, value, valid; in measuring order), predicting at `xs`:
/// FITC's evaluator, SSGPR's posterior, or the exact GP's for the sliding-window SoD.
pub(super) fn fresh_prediction(
    s: &Session,
    measured: &[((f64, f64), f64, bool)],
    cap: usize,
    xs: &[(f64, f64)],
) -> crate::gp::types::Predictive {
    let ok: Vec<_> = measured.iter().filter(|m| m.2).collect();
    let ok = &ok[ok.len().saturating_sub(cap)..];
    let x = faer::Mat::from_fn(
        ok.len(),
        2,
        |i, j| if j == 0 { ok[i].0.0 } else { ok[i].0.1 },
    );
    let y: Vec<f64> = ok.iter().map(|m| m.1).collect();
    let h = s.hyperparameters().unwrap();
    let priors = crate::gp::prior::Priors::default();
    let post: Box<dyn crate::gp::types::Posterior> = match s.spec().method {
        Method::Fitc => Box::new(
            crate::gp::fitc::FitcEvaluator::default()
                .posterior(x.as_ref(), &y, h.points.as_ref().unwrap().as_ref(), h, 0.0)
                .unwrap(),
        ),
        Method::Ssgpr => Box::new(
            crate::gp::ssgpr::SsgprPosterior::new(&crate::gp::types::Dataset { x, y }, h, &priors)
                .unwrap(),
        ),
        Method::SodSlidingWindow => {
            Box::new(crate::gp::exact::ExactPosterior::new(x.as_ref(), &y, h, &priors).unwrap())
        }
        m => panic!("no fresh conditioning for {m:?} here"),
    };
    predict_with(post.as_ref(), xs).unwrap()
}

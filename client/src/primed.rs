//! Both dips of an image with one learner: the second dip's session primed by the first's scan
//! (`docs/design/primed-dips.md`).
//!
//! The first dip is scanned as usual with its session kept open; the second session is created
//! with `CreateSessionRequest.prior_session` naming the first (with its token), so the server
//! takes the first scan's lines as the second's prior map; the first session is closed after.

use std::sync::Arc;

use sqdm_learner_client::proto;

use crate::error::RunError;
use crate::learner::{HandleSlot, LearnerClient};
use crate::plant::Dip;
use crate::report::Report;
use crate::run::{Job, run_job};
use crate::scan::ScanOutcome;
use crate::surface::Surface;

/// Which dip a primed pair scans first.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
#[value(rename_all = "kebab-case")]
pub enum PairOrder {
    /// V- first, then V+ primed by it (`--dips both`).
    #[value(name = "both", alias = "minus-first")]
    MinusFirst,
    /// V+ first, then V- primed by it.
    #[value(name = "both-plus-first", alias = "plus-first")]
    PlusFirst,
}

impl PairOrder {
    /// (first, second).
    pub fn dips(self) -> (Dip, Dip) {
        match self {
            PairOrder::MinusFirst => (Dip::Minus, Dip::Plus),
            PairOrder::PlusFirst => (Dip::Plus, Dip::Minus),
        }
    }

    /// A short name for reports (`minus-first`, `plus-first`).
    pub fn name(self) -> &'static str {
        match self {
            PairOrder::MinusFirst => "minus-first",
            PairOrder::PlusFirst => "plus-first",
        }
    }
}

/// One scan of a pair: its report and outcome.
pub type Scanned = (Report, ScanOutcome);

/// Scans `first` (a learner source), then `second` with its session primed by the first's
/// session; closes the first session after. `second.learner.access` keeps what it had besides
/// the prior.
pub async fn run_primed_pair(
    surface: Arc<Surface>,
    mut first: Job,
    mut second: Job,
    client: LearnerClient,
) -> Result<(Scanned, Scanned), RunError> {
    let slot = HandleSlot::default();
    first.learner.access.keep_open = true;
    first.learner.access.created = Some(slot.clone());
    let a = run_job(surface.clone(), first, Some(client.clone()), |_, _| {}).await?;
    let handle = slot.get().ok_or_else(|| {
        RunError::Config("the first dip's scan created no learner session".into())
    })?;
    second.learner.access.prior_session = Some(handle.clone());
    let b = run_job(surface, second, Some(client.clone()), |_, _| {}).await;
    // Closing is a courtesy (the server evicts idle sessions).
    let first_session = sqdm_learner_client::LearnerSession::attach(client, handle);
    if let Err(e) = first_session.close().await {
        tracing::debug!("closing the first dip's session: {e}");
    }
    Ok((a, b?))
}

/// The measured map of a scan as a prior map (`SessionConfig.prior`): lines not scanned (an
/// aborted scan) are invalid.
pub fn prior_map(outcome: &ScanOutcome, width: usize, lines: usize) -> proto::PriorMap {
    let mut values = vec![0.0; width * lines];
    let mut valid = vec![false; width * lines];
    for (y, line) in outcome.measured.iter().enumerate().take(lines) {
        for (x, &v) in line.iter().enumerate().take(width) {
            if v.is_finite() {
                values[y * width + x] = v;
                valid[y * width + x] = true;
            }
        }
    }
    proto::PriorMap {
        values,
        valid,
        ..Default::default()
    }
}

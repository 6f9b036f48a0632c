//! Wire <-> domain: the session's enums by one table each ([`Wire`]), `TryFrom` for what a
//! client sends (an unknown enum value is an error naming the field), `From` for what the server
//! sends. NaN never leaves the server: an NLML that could
//! not be evaluated is sent as 0 (the failure text says why).

use super::wire::Wire;
use crate::gp::prior::Prior;
use crate::session::dwell::DwellReason;
use crate::session::{
    Dip, FeedforwardPolicy, FitStatus, FitSummary, Grid, GuardReason, InitialHyperparameters,
    LineInput, LinePrediction, PixelPrediction, PixelsInput, Policy, PredictionKind, Predictor,
    PriorConfig, PriorMap, PriorReport, PriorStatus, SessionConfig, SessionError, SessionInfo,
    SessionSpec, SessionState, SodConfig, epoch_seconds,
};

fn invalid(msg: String) -> SessionError {
    SessionError::Invalid(msg)
}

/// The domain value of the config's enum `field` (`config.method`), `None` if not set.
fn decode<D: Wire>(field: &str, v: i32) -> Result<Option<D>, SessionError> {
    D::from_wire(v).map_err(|e| invalid(format!("{field} {e}")))
}

sqdm_proto::wire_enum! {
    impl Wire for Dip => super::Dip {
        Unspecified => Unspecified,
        VMinus => VMinus,
        VPlus => VPlus,
    }
}

sqdm_proto::wire_enum! {
    impl Wire for SessionState => super::SessionState {
        Waiting => Waiting,
        Active => Active,
        Fitting => Fitting,
        Complete => Complete,
    }
}

sqdm_proto::wire_enum! {
    impl Wire for PredictionKind => super::PredictionKind {
        Provisional => Provisional,
        Refined => Refined,
    } absent => Unspecified
}

sqdm_proto::wire_enum! {
    impl Wire for FeedforwardPolicy => super::FeedforwardPolicy {
        Gp => Gp,
        Select => Select,
    } absent => Unspecified
}

sqdm_proto::wire_enum! {
    impl Wire for Predictor => super::Predictor {
        Gp => Gp,
        PreviousLine => PreviousLine,
        Linear => Linear,
        MeasuredLine => MeasuredLine,
        Prior => Prior,
    } absent => Unspecified
}

sqdm_proto::wire_enum! {
    impl Wire for GuardReason => super::GuardReason {
        NonFiniteMean => NonFiniteMean,
        Variance => Variance,
        Envelope => Envelope,
        Step => Step,
    } absent => None
}

sqdm_proto::wire_enum! {
    impl Wire for FitStatus => super::FitStatus {
        None => Unspecified,
        Complete => Complete,
        Cut => Cut,
        Shared => Shared,
        Skipped => Skipped,
        Late => Late,
    }
}

/// The API's name of a feedforward policy (its parameters are not part of the name).
pub fn policy_name(p: Policy) -> &'static str {
    match p {
        Policy::Gp => FeedforwardPolicy::Gp,
        Policy::Select { .. } => FeedforwardPolicy::Select,
    }
    .wire_name()
}

fn named<T>(values: &[(Predictor, T)], f: impl Fn(&T) -> f64) -> Vec<super::NamedValue> {
    values
        .iter()
        .map(|(p, v)| super::NamedValue {
            name: p.name().into(),
            value: f(v),
        })
        .collect()
}

impl TryFrom<&super::SessionConfig> for SessionConfig {
    type Error = SessionError;

    /// Decodes the enums (an unknown value names its field); every other check is
    /// [`SessionSpec::new`]'s.
    fn try_from(c: &super::SessionConfig) -> Result<Self, SessionError> {
        let dip = decode("config.dip", c.dip)?.unwrap_or_default();
        let method = decode("config.method", c.method)?;
        let feedforward = decode("config.feedforward", c.feedforward)?;
        let kernel = decode("config.kernel", c.kernel)?;
        Ok(Self {
            grid: c.grid.as_ref().map(|g| Grid {
                pixels_per_line: g.pixels_per_line,
                lines: g.lines,
                pitch_x: g.pitch_x,
                pitch_y: g.pitch_y,
                origin_x: g.origin_x,
                origin_y: g.origin_y,
            }),
            dip,
            method,
            kernel,
            active_lines: c.active_lines,
            inducing_ratio: c.inducing_ratio,
            initial: c.initial.as_ref().map(|h| InitialHyperparameters {
                length_scales: h.length_scales.clone(),
                signal_std: h.signal_std,
                noise_std: h.noise_std,
                mean: h.mean,
            }),
            priors: c
                .priors
                .iter()
                .map(|p| PriorConfig {
                    parameter: p.parameter.clone(),
                    prior: p.kind.as_ref().map(|k| match *k {
                        super::prior::Kind::Gaussian(g) => Prior::Gaussian {
                            mean: g.mean,
                            std: g.std,
                        },
                        super::prior::Kind::Clamped(v) => Prior::Clamped(v),
                    }),
                })
                .collect(),
            inducing_inputs: c.inducing_inputs.iter().map(|p| (p.x, p.y)).collect(),
            optimize: c.optimize,
            max_evaluations: c.max_evaluations,
            seed: c.seed,
            sod: c.sod.as_ref().map(|s| SodConfig {
                error_threshold: s.error_threshold,
                std_threshold: s.std_threshold,
                clusters: s.clusters,
                active_size: s.active_size,
            }),
            label: c.label.clone(),
            feedforward,
            selection_lines: c.selection_lines,
            selection_margin: c.selection_margin,
            transport_margin_seconds: c.transport_margin_seconds,
            pixel_dwell_s: c.pixel_dwell_s,
            esc_tau_s: c.esc_tau_s,
            esc_likelihood: c.esc_likelihood,
            fit_budget_fraction: c.fit_budget_fraction,
            selection_linear_margin: c.selection_linear_margin,
            bias_min_v: c.bias_min_v,
            bias_max_v: c.bias_max_v,
            max_step_v: c.max_step_v,
            min_pixel_dwell_s: c.min_pixel_dwell_s,
            max_pixel_dwell_s: c.max_pixel_dwell_s,
            dwell_margin_v: c.dwell_margin_v,
            prior: c.prior.as_ref().map(|p| {
                std::sync::Arc::new(PriorMap {
                    values: p.values.clone(),
                    valid: p.valid.clone(),
                    source_session_id: p.source_session_id.clone(),
                })
            }),
        })
    }
}

impl From<&SessionConfig> for super::SessionConfig {
    fn from(c: &SessionConfig) -> Self {
        Self {
            grid: c.grid.map(|g| super::GridGeometry {
                pixels_per_line: g.pixels_per_line,
                lines: g.lines,
                pitch_x: g.pitch_x,
                pitch_y: g.pitch_y,
                origin_x: g.origin_x,
                origin_y: g.origin_y,
            }),
            dip: c.dip.wire(),
            method: Wire::wire_or_absent(c.method),
            kernel: Wire::wire_or_absent(c.kernel),
            active_lines: c.active_lines,
            inducing_ratio: c.inducing_ratio,
            initial: c.initial.as_ref().map(|h| super::Hyperparameters {
                length_scales: h.length_scales.clone(),
                signal_std: h.signal_std,
                noise_std: h.noise_std,
                mean: h.mean,
            }),
            priors: c
                .priors
                .iter()
                .map(|p| super::Prior {
                    parameter: p.parameter.clone(),
                    kind: p.prior.map(|p| match p {
                        Prior::Gaussian { mean, std } => {
                            super::prior::Kind::Gaussian(super::GaussianPrior { mean, std })
                        }
                        Prior::Clamped(v) => super::prior::Kind::Clamped(v),
                    }),
                })
                .collect(),
            inducing_inputs: c
                .inducing_inputs
                .iter()
                .map(|&(x, y)| super::Point { x, y })
                .collect(),
            optimize: c.optimize,
            max_evaluations: c.max_evaluations,
            seed: c.seed,
            sod: c.sod.map(|s| super::SodOptions {
                error_threshold: s.error_threshold,
                std_threshold: s.std_threshold,
                clusters: s.clusters,
                active_size: s.active_size,
            }),
            label: c.label.clone(),
            feedforward: Wire::wire_or_absent(c.feedforward),
            selection_lines: c.selection_lines,
            selection_margin: c.selection_margin,
            transport_margin_seconds: c.transport_margin_seconds,
            pixel_dwell_s: c.pixel_dwell_s,
            esc_tau_s: c.esc_tau_s,
            esc_likelihood: c.esc_likelihood,
            fit_budget_fraction: c.fit_budget_fraction,
            selection_linear_margin: c.selection_linear_margin,
            bias_min_v: c.bias_min_v,
            bias_max_v: c.bias_max_v,
            max_step_v: c.max_step_v,
            min_pixel_dwell_s: c.min_pixel_dwell_s,
            max_pixel_dwell_s: c.max_pixel_dwell_s,
            dwell_margin_v: c.dwell_margin_v,
            prior: c.prior.as_ref().map(|p| super::PriorMap {
                values: p.values.clone(),
                valid: p.valid.clone(),
                source_session_id: p.source_session_id.clone(),
                valid_pixels: p.valid_pixels() as u32,
            }),
        }
    }
}

impl From<&SessionSpec> for super::SessionConfig {
    /// The config as the client sees it, every default filled in; a prior map is echoed by its
    /// source and size, not its values (the store keeps them: `From<&SessionConfig>`).
    fn from(s: &SessionSpec) -> Self {
        let mut c = Self::from(&s.to_config());
        if let Some(p) = c.prior.as_mut() {
            p.values = Vec::new();
            p.valid = Vec::new();
        }
        c
    }
}

impl From<&PriorReport> for super::PriorReport {
    fn from(r: &PriorReport) -> Self {
        let (status, reason) = match &r.status {
            PriorStatus::InUse => (super::prior_report::Status::InUse, String::new()),
            PriorStatus::Rejected(why) => (super::prior_report::Status::Rejected, why.clone()),
        };
        Self {
            status: status as i32,
            reason,
            scale: if r.scale.is_finite() { r.scale } else { 0.0 },
            explained: if r.explained.is_finite() {
                r.explained
            } else {
                0.0
            },
            lines_served: r.lines_served,
        }
    }
}

impl From<super::ScanLine> for LineInput {
    fn from(l: super::ScanLine) -> Self {
        Self {
            index: l.line_index,
            values: l.values,
            valid: l.valid,
            budget_seconds: l.budget_seconds,
            feedforward: l.feedforward,
            pixel_dwell_s: l.pixel_dwell_s,
        }
    }
}

impl From<&LineInput> for super::ScanLine {
    fn from(l: &LineInput) -> Self {
        Self {
            line_index: l.index,
            values: l.values.clone(),
            valid: l.valid.clone(),
            budget_seconds: l.budget_seconds,
            feedforward: l.feedforward.clone(),
            pixel_dwell_s: l.pixel_dwell_s,
        }
    }
}

impl From<super::ScanPixels> for PixelsInput {
    fn from(c: super::ScanPixels) -> Self {
        Self {
            line_index: c.line_index,
            first_pixel: c.first_pixel,
            values: c.values,
            valid: c.valid,
            no_prediction: c.no_prediction,
            budget_seconds: c.budget_seconds,
            feedforward: c.feedforward,
            pixel_dwell_s: c.pixel_dwell_s,
        }
    }
}

impl From<&PixelsInput> for super::ScanPixels {
    fn from(c: &PixelsInput) -> Self {
        Self {
            line_index: c.line_index,
            first_pixel: c.first_pixel,
            values: c.values.clone(),
            valid: c.valid.clone(),
            no_prediction: c.no_prediction,
            budget_seconds: c.budget_seconds,
            feedforward: c.feedforward.clone(),
            pixel_dwell_s: c.pixel_dwell_s,
        }
    }
}

impl From<PixelPrediction> for super::PixelPrediction {
    fn from(p: PixelPrediction) -> Self {
        Self {
            line_index: p.line_index,
            first_pixel: p.first_pixel,
            current_mean: p.current_mean,
            current_variance: p.current_variance,
            has_next_line: p.next_line.is_some(),
            next_line: p.next_line.unwrap_or(0),
            next_mean: p.next_mean,
            next_variance: p.next_variance,
            noise_variance: p.noise_variance,
            model_version: p.model_version,
            points_used: p.points_used,
            current_guard: Wire::wire_or_absent(p.current_guard),
            next_guard: Wire::wire_or_absent(p.next_guard),
            predictor: p.predictor.wire(),
        }
    }
}

impl From<&FitSummary> for super::FitSummary {
    fn from(f: &FitSummary) -> Self {
        Self {
            hyperparameters: f
                .hyperparameters
                .iter()
                .map(|(name, value)| super::NamedValue {
                    name: name.clone(),
                    value: *value,
                })
                .collect(),
            nlml: f.finite_nlml().unwrap_or(0.0),
            evaluations: f.evaluations,
            fit_seconds: f.fit_seconds,
            deadline_hit: f.deadline_hit,
            converged: f.converged,
            failure: f.failure.clone(),
            status: f.status.wire(),
            reason: f.reason.clone(),
            esc_tau_s: f.esc_tau_s.unwrap_or(0.0),
        }
    }
}

impl From<LinePrediction> for super::LinePrediction {
    /// Moves the per-pixel vectors (a prediction is sent once).
    fn from(p: LinePrediction) -> Self {
        Self {
            target_line: p.target_line,
            source_line: p.source_line,
            kind: p.kind.wire(),
            fit: Some((&p.fit).into()),
            mean: p.mean,
            variance: p.variance,
            noise_variance: p.noise_variance,
            model_version: p.model_version,
            points_used: p.points_used,
            predictor: p.predictor.wire(),
            guard: Wire::wire_or_absent(p.guard),
            dwell: p.dwell.map(|d| super::DwellAdvice {
                pixel_dwell_s: d.pixel_dwell_s,
                reason: match d.reason {
                    DwellReason::Variance => super::DwellReason::Variance,
                    DwellReason::Change => super::DwellReason::Change,
                    DwellReason::EscMargin => super::DwellReason::EscMargin,
                    DwellReason::MinLimit => super::DwellReason::MinLimit,
                    DwellReason::MaxLimit => super::DwellReason::MaxLimit,
                } as i32,
                expected_error_v: d.expected_error_v,
                error_slope_v: d.error_slope_v,
            }),
            prior: p.prior.as_ref().map(Into::into),
        }
    }
}

impl From<&SessionInfo> for super::SessionInfo {
    fn from(i: &SessionInfo) -> Self {
        Self {
            session_id: i.session_id.clone(),
            config: Some((&i.spec).into()),
            state: i.state.wire(),
            lines_received: i.lines_received,
            last_line_index: i.last_line.map_or(-1, |v| v as i32),
            model_version: i.model_version,
            last_fit: Some((&i.last_fit).into()),
            inducing_inputs: i
                .inducing_inputs
                .iter()
                .map(|&(x, y)| super::Point { x, y })
                .collect(),
            created_at: epoch_seconds(i.created_at),
            updated_at: epoch_seconds(i.updated_at),
            active_points: i.active_points,
            active_first_line: i.model_lines.first().map_or(-1, |&l| l as i32),
            active_last_line: i.model_lines.last().map_or(-1, |&l| l as i32),
            predictor_lines: named(&i.predictor_lines, |&n| n as f64),
            predictor_rms_error: named(&i.predictor_rms_error, |&e| e),
            refined_on_time: i.timeliness.on_time,
            refined_late: i.timeliness.late,
            refined_skipped: i.timeliness.skipped,
            fits_shared: i.timeliness.shared,
            guard_replacements: i
                .guard_replacements
                .iter()
                .map(|(r, n)| super::NamedValue {
                    name: r.name().into(),
                    value: *n as f64,
                })
                .collect(),
            envelope_min_v: i.guard_bounds.map_or(0.0, |b| b.lo),
            envelope_max_v: i.guard_bounds.map_or(0.0, |b| b.hi),
            max_step_v: i.guard_bounds.map_or(0.0, |b| b.max_step),
            esc_lag_gain: i.esc_lag_gain.unwrap_or(0.0),
            esc_tau_in_force_s: i.esc_tau_in_force_s.unwrap_or(0.0),
            lines_other_dwell: i.lines_other_dwell,
            esc_tau_learned_s: i.esc_tau_learned_s.unwrap_or(0.0),
            prior: i.prior.as_ref().map(Into::into),
        }
    }
}

impl From<&SessionInfo> for super::SessionSummary {
    fn from(i: &SessionInfo) -> Self {
        Self {
            session_id: i.session_id.clone(),
            label: i.spec.label.clone(),
            method: i.spec.method.wire(),
            dip: i.spec.dip.wire(),
            state: i.state.wire(),
            lines_received: i.lines_received,
            lines: i.spec.grid.lines,
            model_version: i.model_version,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto;
    use crate::session::SessionDefaults;

    fn config() -> proto::SessionConfig {
        proto::SessionConfig {
            grid: Some(proto::GridGeometry {
                pixels_per_line: 8,
                lines: 6,
                pitch_x: 1.0,
                pitch_y: 2.0,
                origin_x: 10.0,
                origin_y: -5.0,
            }),
            ..Default::default()
        }
    }

    fn spec(c: &proto::SessionConfig) -> Result<SessionSpec, SessionError> {
        SessionSpec::new(
            Some(&SessionConfig::try_from(c)?),
            &SessionDefaults::default(),
        )
    }

    #[test]
    fn a_filled_config_round_trips_through_the_wire() {
        let mut c = config();
        c.priors = vec![proto::Prior {
            parameter: "log_sn".into(),
            kind: Some(proto::prior::Kind::Gaussian(proto::GaussianPrior {
                mean: -3.0,
                std: 1.0,
            })),
        }];
        c.inducing_inputs = vec![proto::Point { x: 1.0, y: 2.0 }];
        c.dip = proto::Dip::VPlus as i32;
        c.label = "V- of molecule A".into();
        let s = spec(&c).unwrap();
        let back = proto::SessionConfig::from(&s);
        assert_eq!(back.method, proto::Method::Fitc as i32);
        assert_eq!(back.kernel, proto::KernelForm::Isotropic as i32);
        assert_eq!(back.active_lines, 5);
        assert_eq!(back.optimize, Some(true));
        assert_eq!(back.dip, proto::Dip::VPlus as i32);
        assert_eq!(back.feedforward, proto::FeedforwardPolicy::Select as i32);
        assert_eq!(back.selection_lines, 2);
        assert_eq!(back.selection_margin, 0.5);
        assert_eq!((back.pixel_dwell_s, back.esc_tau_s), (0.0, 0.0));
        let again = spec(&back).unwrap();
        assert_eq!(again, s);
        assert_eq!(proto::SessionConfig::from(&again), back);
    }

    #[test]
    fn the_escs_lag_goes_through_the_wire_both_ways() {
        let mut c = config();
        c.pixel_dwell_s = 0.026;
        c.esc_tau_s = 0.04;
        let s = spec(&c).unwrap();
        assert_eq!(
            s.esc_lag,
            Some(crate::session::EscLag {
                pixel_dwell_s: 0.026,
                tau_s: 0.04
            })
        );
        let back = proto::SessionConfig::from(&s);
        assert_eq!((back.pixel_dwell_s, back.esc_tau_s), (0.026, 0.04));
    }

    #[test]
    fn the_fit_budget_fraction_goes_through_the_wire_both_ways() {
        let s = spec(&config()).unwrap();
        assert_eq!(
            s.fit_budget_fraction,
            crate::session::DEFAULT_FIT_BUDGET_FRACTION
        );
        let mut c = config();
        c.fit_budget_fraction = 0.25;
        let s = spec(&c).unwrap();
        assert_eq!(s.fit_budget_fraction, 0.25);
        let back = proto::SessionConfig::from(&s);
        assert_eq!(back.fit_budget_fraction, 0.25);
        assert_eq!(spec(&back).unwrap(), s);
        c.fit_budget_fraction = 2.0;
        match spec(&c) {
            Err(SessionError::Invalid(m)) => assert!(m.starts_with("config.fit_budget_fraction")),
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn a_lines_feedforward_goes_through_the_wire_both_ways() {
        let l = proto::ScanLine {
            line_index: 3,
            values: vec![0.1, 0.2],
            valid: vec![],
            budget_seconds: 1.0,
            feedforward: vec![0.15, 0.25],
            pixel_dwell_s: 0.0,
        };
        let input = LineInput::from(l.clone());
        assert_eq!(input.feedforward, vec![0.15, 0.25]);
        assert_eq!(proto::ScanLine::from(&input), l);
        let empty = LineInput::from(proto::ScanLine {
            feedforward: vec![],
            ..l
        });
        assert!(empty.feedforward.is_empty());
    }

    #[test]
    fn unknown_enum_values_name_the_field() {
        let msg = |c: &proto::SessionConfig| match SessionConfig::try_from(c) {
            Err(SessionError::Invalid(m)) => m,
            other => panic!("expected an invalid config, got {other:?}"),
        };
        let mut c = config();
        c.method = 42;
        assert_eq!(msg(&c), "config.method 42 is not a known Method");
        let mut c = config();
        c.dip = 9;
        assert_eq!(msg(&c), "config.dip 9 is not a known Dip");
        let mut c = config();
        c.kernel = -1;
        assert_eq!(msg(&c), "config.kernel -1 is not a known KernelForm");
        let mut c = config();
        c.feedforward = 7;
        assert_eq!(
            msg(&c),
            "config.feedforward 7 is not a known FeedforwardPolicy"
        );
        // The paper's policy goes through the wire both ways.
        let mut c = config();
        c.feedforward = proto::FeedforwardPolicy::Gp as i32;
        let s = spec(&c).unwrap();
        assert_eq!(s.feedforward, crate::session::Policy::Gp);
        assert_eq!(
            proto::SessionConfig::from(&s).feedforward,
            proto::FeedforwardPolicy::Gp as i32
        );
        // A prior without a kind reaches the session, which names it.
        let mut c = config();
        c.priors = vec![proto::Prior {
            parameter: "log_sf".into(),
            kind: None,
        }];
        assert_eq!(
            spec(&c).unwrap_err().to_string(),
            "config.priors[0] needs `gaussian` or `clamped`"
        );
    }

    /// Every row of a table reads back as itself, and the absent value as `None`.
    fn round_trips<D: Wire + PartialEq + std::fmt::Debug>() {
        for &(d, p) in D::TABLE {
            assert!(d.to_wire() == p);
            assert_eq!(D::from_wire(d.wire()), Ok(Some(d)));
        }
        if let Some(a) = D::ABSENT {
            assert_eq!(D::from_wire(sqdm_proto::ProtoEnum::value(a)), Ok(None));
        }
    }

    #[test]
    fn every_enum_table_maps_both_ways() {
        round_trips::<crate::gp::types::Method>();
        round_trips::<crate::gp::types::KernelForm>();
        round_trips::<Dip>();
        round_trips::<SessionState>();
        round_trips::<PredictionKind>();
        round_trips::<FeedforwardPolicy>();
        round_trips::<Predictor>();
        round_trips::<GuardReason>();
        round_trips::<FitStatus>();
        assert_eq!(FitStatus::None.wire_name(), "FIT_STATUS_UNSPECIFIED");
        assert_eq!(
            SessionState::from_wire(proto::SessionState::Closed as i32)
                .unwrap_err()
                .to_string(),
            "5 is not a known SessionState"
        );
    }

    #[test]
    fn a_nan_nlml_is_sent_as_zero() {
        let f = FitSummary {
            nlml: f64::NAN,
            failure: "fit failed: no step".into(),
            ..FitSummary::default()
        };
        let p = proto::FitSummary::from(&f);
        assert_eq!(p.nlml, 0.0);
        assert_eq!(p.failure, f.failure);
    }

    #[test]
    fn the_predictor_and_its_counts_go_on_the_wire_by_name() {
        let mut s = crate::session::Session::new(spec(&config()).unwrap()).unwrap();
        let line = s
            .validate_line(
                LineInput {
                    index: 0,
                    values: vec![0.1; 8],
                    valid: Vec::new(),
                    budget_seconds: 0.0,
                    feedforward: Vec::new(),
                    pixel_dwell_s: 0.0,
                },
                &SessionDefaults::default(),
            )
            .unwrap();
        let crate::session::LineOutcome::Predicted(p) =
            s.accept_line(line, std::time::Instant::now())
        else {
            panic!("no prediction")
        };
        // No score yet: the default policy serves the previous line.
        assert_eq!(p.predictor, Predictor::PreviousLine);
        assert_eq!(
            proto::LinePrediction::from(p).predictor,
            proto::Predictor::PreviousLine as i32
        );
        let info = proto::SessionInfo::from(&s.info("x", false));
        assert_eq!(
            info.predictor_lines,
            vec![proto::NamedValue {
                name: "previous_line".into(),
                value: 1.0
            }]
        );
        assert!(info.predictor_rms_error.is_empty());
    }
}

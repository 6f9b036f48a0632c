//! The feedback part: a sinusoidal-dither extremum seeking controller that minimises df
//! (`plant-model.md`, "The feedback part"):
//! `Vb = V_FF + u + a sin(wt)`, `xi = HPF[df](t) sin(wt - phi)`, `du/dt = -k xi`.
//!
//! A real ESC is not known that well: its effective time constant depends on the dither, the gain
//! and the dip's curvature, and its loop may hold more than the integrator. So the simulated one
//! can differ from what the client tells the learner ([`EscConfig::stated_tau_factor`]), and can
//! be other than first order: a rate-limited integrator ([`EscConfig::slew_limit_v_per_s`]) or a
//! second pole, a low-pass on the demodulated signal ([`EscConfig::demod_lowpass_s`]).

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::plant::PlantConfig;

/// ESC parameters; defaults as in `plant-model.md`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EscConfig {
    /// Dither frequency f, Hz.
    pub dither_hz: f64,
    /// Dither amplitude a, V.
    pub dither_amplitude_v: f64,
    /// Corner of the first-order high-pass on df, Hz.
    pub highpass_hz: f64,
    /// Wanted convergence time constant `tau_esc = 2 w^2 / (k a d)`, s; sets the gain k.
    pub tau_esc_s: f64,
    /// Demodulate with `phi = atan(omega tau_sensor)` (the sensor's lag at the dither frequency).
    pub phase_compensation: bool,
    /// Simulation samples per dither period. 40 (dt = 1/1600 s at 40 Hz) keeps the demodulated
    /// sine's discretisation error well below 1 % and dt = 0.4 tau_sensor, so the sampled sensor and
    /// high-pass stay accurate (both are discretised exactly for a held input); 20 still works and
    /// halves the cost, which the tests use.
    pub samples_per_period: u32,
    /// The time constant the client states to the learner (`esc_tau_s`) is this factor times
    /// `tau_esc_s`, the one the simulated ESC runs: 1 = the truth, 2 = the ESC tracks twice as
    /// fast as stated.
    #[serde(skip_serializing_if = "is_one")]
    pub stated_tau_factor: f64,
    /// Largest rate of change of the integrator u, V/s (a rate-limited ESC); 0 = no limit.
    #[serde(skip_serializing_if = "is_zero")]
    pub slew_limit_v_per_s: f64,
    /// Time constant of a first-order low-pass on the demodulated signal xi, s (a second pole in
    /// the loop: the ESC is no longer first order); 0 = none.
    #[serde(skip_serializing_if = "is_zero")]
    pub demod_lowpass_s: f64,
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl Default for EscConfig {
    fn default() -> Self {
        Self {
            dither_hz: 40.0,
            dither_amplitude_v: 0.007,
            highpass_hz: 10.0,
            tau_esc_s: 0.040,
            phase_compensation: true,
            samples_per_period: 40,
            stated_tau_factor: 1.0,
            slew_limit_v_per_s: 0.0,
            demod_lowpass_s: 0.0,
        }
    }
}

impl EscConfig {
    /// The time constant the client tells the learner, s: `stated_tau_factor * tau_esc_s`.
    pub fn stated_tau_s(&self) -> f64 {
        self.stated_tau_factor * self.tau_esc_s
    }

    /// The ESC is the first-order one the learner's lag model assumes, with the time constant
    /// stated.
    pub fn is_as_stated(&self) -> bool {
        self.stated_tau_factor == 1.0
            && self.slew_limit_v_per_s == 0.0
            && self.demod_lowpass_s == 0.0
    }

    /// Checks the values a scan needs (the message names the field).
    pub fn check(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(format!("esc.{name} must be a finite number > 0, not {v}"))
            }
        };
        let non_negative = |name: &str, v: f64| {
            if v >= 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(format!(
                    "esc.{name} must be a finite number >= 0 (0 = off), not {v}"
                ))
            }
        };
        positive("dither_hz", self.dither_hz)?;
        positive("dither_amplitude_v", self.dither_amplitude_v)?;
        positive("tau_esc_s", self.tau_esc_s)?;
        positive("stated_tau_factor", self.stated_tau_factor)?;
        non_negative("slew_limit_v_per_s", self.slew_limit_v_per_s)?;
        non_negative("demod_lowpass_s", self.demod_lowpass_s)
    }

    /// The simulation time step, s.
    pub fn dt(&self) -> f64 {
        1.0 / (self.dither_hz * f64::from(self.samples_per_period.max(4)))
    }

    /// The integrator gain k (V per Hz s) from `tau_esc = 2 w^2 / (k a d)`.
    pub fn gain(&self, plant: &PlantConfig) -> f64 {
        2.0 * plant.dip_width_v * plant.dip_width_v
            / (self.tau_esc_s * self.dither_amplitude_v * plant.dip_depth_hz)
    }

    /// The demodulation phase, rad.
    pub fn phase(&self, plant: &PlantConfig) -> f64 {
        if self.phase_compensation {
            (2.0 * PI * self.dither_hz * plant.sensor_tau_s).atan()
        } else {
            0.0
        }
    }
}

/// How the simulated ESC differs from what the client tells the learner: one value of the
/// family benchmark's `--esc` dimension and of `scan --esc`.
///
/// Spelt `true` (the ESC as stated), or `+`-joined parts: `tau:F` (the stated time constant is
/// F times the true one), `slew:S` (the integrator's rate is limited to S V/s), `pole2:T` (a
/// low-pass of time constant T s on the demodulated signal). `tau:2+slew:0.5` is both.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EscMismatch {
    /// [`EscConfig::stated_tau_factor`].
    pub stated_tau_factor: f64,
    /// [`EscConfig::slew_limit_v_per_s`].
    pub slew_limit_v_per_s: f64,
    /// [`EscConfig::demod_lowpass_s`].
    pub demod_lowpass_s: f64,
}

impl Default for EscMismatch {
    fn default() -> Self {
        Self {
            stated_tau_factor: 1.0,
            slew_limit_v_per_s: 0.0,
            demod_lowpass_s: 0.0,
        }
    }
}

impl EscMismatch {
    /// `cfg` with this mismatch (its other fields as they are).
    pub fn apply(&self, cfg: &EscConfig) -> EscConfig {
        EscConfig {
            stated_tau_factor: self.stated_tau_factor,
            slew_limit_v_per_s: self.slew_limit_v_per_s,
            demod_lowpass_s: self.demod_lowpass_s,
            ..cfg.clone()
        }
    }

    /// The mismatch of `cfg`.
    pub fn of(cfg: &EscConfig) -> Self {
        Self {
            stated_tau_factor: cfg.stated_tau_factor,
            slew_limit_v_per_s: cfg.slew_limit_v_per_s,
            demod_lowpass_s: cfg.demod_lowpass_s,
        }
    }

    /// The same physical ESC stated truthfully: what sources that tell the learner nothing see.
    pub fn physical(&self) -> Self {
        Self {
            stated_tau_factor: 1.0,
            ..*self
        }
    }
}

impl std::fmt::Display for EscMismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut parts = Vec::new();
        if self.stated_tau_factor != 1.0 {
            parts.push(format!("tau:{}", self.stated_tau_factor));
        }
        if self.slew_limit_v_per_s != 0.0 {
            parts.push(format!("slew:{}", self.slew_limit_v_per_s));
        }
        if self.demod_lowpass_s != 0.0 {
            parts.push(format!("pole2:{}", self.demod_lowpass_s));
        }
        if parts.is_empty() {
            f.write_str("true")
        } else {
            f.write_str(&parts.join("+"))
        }
    }
}

impl std::str::FromStr for EscMismatch {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let mut m = Self::default();
        let s = s.trim();
        if s == "true" {
            return Ok(m);
        }
        let usage = "(e.g. true, tau:0.5, slew:0.5, pole2:0.04, tau:2+slew:0.5)";
        for part in s.split('+').map(str::trim) {
            let (key, value) = part
                .split_once(':')
                .ok_or_else(|| format!("bad ESC mismatch `{part}` {usage}"))?;
            let v: f64 = value
                .trim()
                .parse()
                .map_err(|_| format!("bad number `{value}` in ESC mismatch `{part}` {usage}"))?;
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!(
                    "ESC mismatch `{part}`: the value must be a finite number > 0"
                ));
            }
            match key.trim() {
                "tau" => m.stated_tau_factor = v,
                "slew" => m.slew_limit_v_per_s = v,
                "pole2" => m.demod_lowpass_s = v,
                k => {
                    return Err(format!(
                        "unknown ESC mismatch `{k}` in `{part}`: tau, slew or pole2 {usage}"
                    ));
                }
            }
        }
        Ok(m)
    }
}

/// The controller's state. Time is global (the dither phase runs on across pixels and lines).
#[derive(Clone, Debug)]
pub struct Esc {
    omega: f64,
    amplitude: f64,
    k: f64,
    phi: f64,
    dt: f64,
    /// `RC / (RC + dt)` of the discrete first-order high-pass.
    hp_alpha: f64,
    hp_out: f64,
    hp_prev_in: Option<f64>,
    /// `1 - exp(-dt / T)` of the low-pass on xi, when there is one.
    lp_beta: Option<f64>,
    lp_out: f64,
    /// Largest change of u in one step, V, when the rate is limited.
    max_du: Option<f64>,
    /// The integrator: the feedback part of Vb, V.
    pub u: f64,
    step: u64,
}

impl Esc {
    /// A controller with integrator at `u0`.
    pub fn new(cfg: &EscConfig, plant: &PlantConfig, u0: f64) -> Self {
        let dt = cfg.dt();
        let rc = 1.0 / (2.0 * PI * cfg.highpass_hz.max(1e-9));
        Self {
            omega: 2.0 * PI * cfg.dither_hz,
            amplitude: cfg.dither_amplitude_v,
            k: cfg.gain(plant),
            phi: cfg.phase(plant),
            dt,
            hp_alpha: rc / (rc + dt),
            hp_out: 0.0,
            hp_prev_in: None,
            lp_beta: (cfg.demod_lowpass_s > 0.0).then(|| 1.0 - (-dt / cfg.demod_lowpass_s).exp()),
            lp_out: 0.0,
            max_du: (cfg.slew_limit_v_per_s > 0.0).then(|| cfg.slew_limit_v_per_s * dt),
            u: u0,
            step: 0,
        }
    }

    /// The time step, s.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Current simulated time, s.
    pub fn time(&self) -> f64 {
        self.step as f64 * self.dt
    }

    /// The dither to add to the bias at the current sample.
    #[inline]
    pub fn dither(&self) -> f64 {
        self.amplitude * (self.omega * self.time()).sin()
    }

    /// Resets the integrator to `u`, the high-pass and the low-pass on xi (as after a long
    /// backward scan).
    pub fn reset(&mut self, u: f64) {
        self.u = u;
        self.hp_out = 0.0;
        self.hp_prev_in = None;
        self.lp_out = 0.0;
    }

    /// Consumes one df reading taken at the current sample and advances time by dt.
    #[inline]
    pub fn update(&mut self, df_measured: f64) {
        let prev = self.hp_prev_in.unwrap_or(df_measured);
        self.hp_out = self.hp_alpha * (self.hp_out + df_measured - prev);
        self.hp_prev_in = Some(df_measured);
        let mut xi = self.hp_out * (self.omega * self.time() - self.phi).sin();
        if let Some(b) = self.lp_beta {
            self.lp_out += b * (xi - self.lp_out);
            xi = self.lp_out;
        }
        // Without the options this is `u -= k xi dt`, the same operations in the same order.
        let mut du = self.k * xi * self.dt;
        if let Some(m) = self.max_du {
            du = du.clamp(-m, m);
        }
        self.u -= du;
        self.step += 1;
    }
}

/// Runs the ESC alone on a fixed spectrum (dip centres `c_minus`, `c_plus`) from `v_start` for
/// `seconds`, returning the trajectory of `u` sampled every step. For tests and tuning.
pub fn settle(
    plant: &PlantConfig,
    esc_cfg: &EscConfig,
    c_minus: f64,
    c_plus: f64,
    v_start: f64,
    seconds: f64,
    seed: u64,
) -> Vec<f64> {
    use crate::plant::{Sensor, SimRng};
    use rand::SeedableRng;
    let mut rng = SimRng::seed_from_u64(seed);
    let mut esc = Esc::new(esc_cfg, plant, v_start);
    let mut sensor = Sensor::new(plant, esc.dt(), plant.df(v_start, c_minus, c_plus));
    let n = (seconds / esc.dt()).ceil() as usize;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let vb = esc.u + esc.dither();
        let m = sensor.step(plant.df(vb, c_minus, c_plus), &mut rng);
        esc.update(m);
        out.push(esc.u);
    }
    out
}

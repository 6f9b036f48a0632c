//! The plant: the NC-AFM frequency-shift spectrum df(Vb, r) with its two dips, the PLL sensor that
//! reads it, and the true V-(r), V+(r) as the spectrum's minima (`plant-model.md`, "The spectrum").

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Which of the spectrum's two dips a scan tracks.
/// On the command line `minus`/`plus`, also spelled `v-`, `V-`, `vminus` (and so for plus).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
#[value(rename_all = "kebab-case")]
pub enum Dip {
    /// The dip at negative bias, V-(r).
    #[value(alias = "v-", alias = "V-", alias = "vminus")]
    Minus,
    /// The dip at positive bias, V+(r).
    #[value(alias = "v+", alias = "V+", alias = "vplus")]
    Plus,
}

impl Dip {
    /// A short name for file names and tables ("vminus", "vplus").
    pub fn tag(self) -> &'static str {
        match self {
            Dip::Minus => "vminus",
            Dip::Plus => "vplus",
        }
    }

    /// The paper's name, for titles and tables ("V-", "V+").
    pub fn label(self) -> &'static str {
        match self {
            Dip::Minus => "V-",
            Dip::Plus => "V+",
        }
    }
}

/// Line shape of a dip.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum DipShape {
    /// `D(v) = -d exp(-v^2 / (2 w^2))`.
    #[default]
    Gaussian,
    /// `D(v) = -d / (1 + v^2 / (2 w^2))`: the same depth and curvature at the centre as the Gaussian
    /// (so the ESC gain formula holds unchanged), with heavier tails.
    Lorentzian,
}

/// The spectrum and sensor parameters; defaults as in `plant-model.md`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlantConfig {
    /// Background offset df0, Hz.
    pub df0_hz: f64,
    /// Background curvature kappa, Hz/V^2.
    pub kappa_hz_per_v2: f64,
    /// Contact potential difference Vcpd, V (the background's maximum).
    pub vcpd_v: f64,
    /// Dip depth d, Hz.
    pub dip_depth_hz: f64,
    /// Dip width w, V.
    pub dip_width_v: f64,
    /// Dip line shape.
    pub dip_shape: DipShape,
    /// White measurement noise after the sensor, standard deviation per simulation sample, Hz.
    pub noise_std_hz: f64,
    /// Time constant of the PLL's first-order low-pass, s.
    pub sensor_tau_s: f64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            df0_hz: -3.0,
            kappa_hz_per_v2: 0.3,
            vcpd_v: 0.2,
            dip_depth_hz: 1.0,
            dip_width_v: 0.020,
            dip_shape: DipShape::Gaussian,
            noise_std_hz: 0.010,
            sensor_tau_s: 1.6e-3,
        }
    }
}

impl PlantConfig {
    /// One dip's contribution `D(v)` at offset `v` from its centre.
    #[inline]
    pub fn dip(&self, v: f64) -> f64 {
        let s = v * v / (2.0 * self.dip_width_v * self.dip_width_v);
        match self.dip_shape {
            DipShape::Gaussian => -self.dip_depth_hz * (-s).exp(),
            DipShape::Lorentzian => -self.dip_depth_hz / (1.0 + s),
        }
    }

    /// The noiseless spectrum at bias `vb` with dip centres `c_minus`, `c_plus`.
    #[inline]
    pub fn df(&self, vb: f64, c_minus: f64, c_plus: f64) -> f64 {
        let b = vb - self.vcpd_v;
        self.df0_hz - self.kappa_hz_per_v2 * b * b + self.dip(vb - c_minus) + self.dip(vb - c_plus)
    }

    /// The true V-(r) or V+(r): the argmin of the noiseless spectrum over Vb < 0 (Vb > 0), found by
    /// golden-section search on `[c - 2w, c + 2w]` around the dip centre `c`, where the dip plus the
    /// background is unimodal (the dip's curvature d/w^2 ~ 2500 Hz/V^2 dwarfs 2 kappa). The result
    /// is clipped to its half-axis, as the definition requires.
    pub fn true_minimum(&self, dip: Dip, c_minus: f64, c_plus: f64) -> f64 {
        let c = match dip {
            Dip::Minus => c_minus,
            Dip::Plus => c_plus,
        };
        let w = self.dip_width_v;
        let (mut lo, mut hi) = (c - 2.0 * w, c + 2.0 * w);
        match dip {
            Dip::Minus => hi = hi.min(0.0),
            Dip::Plus => lo = lo.max(0.0),
        }
        if lo >= hi {
            return lo.min(hi);
        }
        golden_section(|v| self.df(v, c_minus, c_plus), lo, hi, 1e-10)
    }
}

/// Minimises a unimodal `f` on `[a, b]` to an interval shorter than `tol`.
pub fn golden_section(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64, tol: f64) -> f64 {
    const INV_PHI: f64 = 0.618_033_988_749_894_9;
    let mut x1 = b - INV_PHI * (b - a);
    let mut x2 = a + INV_PHI * (b - a);
    let (mut f1, mut f2) = (f(x1), f(x2));
    // 200 iterations shrink any interval by 0.618^200 ~ 1e-42: a hard stop if tol is tiny.
    for _ in 0..200 {
        if (b - a).abs() < tol {
            break;
        }
        if f1 < f2 {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - INV_PHI * (b - a);
            f1 = f(x1);
        } else {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + INV_PHI * (b - a);
            f2 = f(x2);
        }
    }
    0.5 * (a + b)
}

/// The PLL that reads df: a first-order low-pass (discretised exactly for a piecewise-constant input)
/// followed by white noise.
#[derive(Clone, Debug)]
pub struct Sensor {
    /// `1 - exp(-dt / tau)`.
    beta: f64,
    state: f64,
    noise: Option<Normal<f64>>,
}

impl Sensor {
    /// A sensor sampled every `dt` seconds, starting settled at `initial` Hz.
    pub fn new(cfg: &PlantConfig, dt: f64, initial: f64) -> Self {
        let beta = if cfg.sensor_tau_s > 0.0 {
            1.0 - (-dt / cfg.sensor_tau_s).exp()
        } else {
            1.0
        };
        let noise = (cfg.noise_std_hz > 0.0)
            .then(|| Normal::new(0.0, cfg.noise_std_hz).ok())
            .flatten();
        Self {
            beta,
            state: initial,
            noise,
        }
    }

    /// Sets the filter state (a settled sensor reading `value`).
    pub fn reset(&mut self, value: f64) {
        self.state = value;
    }

    /// Advances one sample with true input `df` and returns the noisy reading.
    #[inline]
    pub fn step<R: Rng>(&mut self, df: f64, rng: &mut R) -> f64 {
        self.state += self.beta * (df - self.state);
        match &self.noise {
            Some(n) => self.state + n.sample(rng),
            None => self.state,
        }
    }
}

/// The random generator every simulation uses (seeded, portable).
pub type SimRng = ChaCha8Rng;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimum_sits_a_fraction_of_a_mv_off_the_centre_towards_vcpd() {
        let p = PlantConfig::default();
        let vm = p.true_minimum(Dip::Minus, -1.0, 1.5);
        let vp = p.true_minimum(Dip::Plus, -1.0, 1.5);
        // Background slope -2 kappa (c - Vcpd) over curvature d/w^2: 0.72/2500 V ~ 0.29 mV.
        let off_m = vm + 1.0;
        let off_p = vp - 1.5;
        assert!(off_m < 0.0 && off_m > -1e-3, "{off_m}");
        assert!(off_p > 0.0 && off_p < 1e-3, "{off_p}");
        assert!((off_m + 0.72 / 2500.0).abs() < 2e-5, "{off_m}");
        // It is a minimum of df.
        let f = |v| p.df(v, -1.0, 1.5);
        assert!(f(vm) < f(vm + 1e-4) && f(vm) < f(vm - 1e-4));
    }

    #[test]
    fn lorentzian_has_the_gaussian_curvature() {
        let g = PlantConfig::default();
        let l = PlantConfig {
            dip_shape: DipShape::Lorentzian,
            ..g.clone()
        };
        let h = 1e-4;
        let c = |p: &PlantConfig| (p.dip(h) - 2.0 * p.dip(0.0) + p.dip(-h)) / (h * h);
        assert!((c(&g) - c(&l)).abs() / c(&g) < 1e-3);
        assert!(l.dip(0.06) < g.dip(0.06));
    }
}

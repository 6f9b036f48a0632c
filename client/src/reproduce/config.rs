//! What the reproduction scans: the plans per surface and the settings they share.

use serde::{Deserialize, Serialize};

use crate::esc::EscConfig;
use crate::learner::LearnerOptions;
use crate::plant::{Dip, PlantConfig};
use crate::scan::ScanConfig;
use crate::source::Source;
use crate::surface::{SurfaceConfig, SurfaceKind};

/// What to scan on one surface.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SurfacePlan {
    /// The surface.
    pub surface: SurfaceKind,
    /// Dips.
    pub dips: Vec<Dip>,
    /// Feedforward sources.
    pub methods: Vec<Source>,
    /// Total scan times, s.
    pub times_s: Vec<f64>,
    /// Measure FITC's compute time per line on this surface (V+, shortest completing time).
    pub comptime: bool,
    /// Scan only lines `first .. first + count` of the surface (a band of the same image), to
    /// bound the cost of the learner scans on large surfaces; `None` = the whole surface.
    #[serde(default)]
    pub band: Option<(usize, usize)>,
    /// Also measure FITC's compute time (V+, alone) at these total scan times, s.
    #[serde(default)]
    pub comptime_at: Vec<f64>,
    /// CG evaluations per fit on this surface, overriding the config's learner options (R2's
    /// learner scans would otherwise cost hours of CPU; see docs/results/paper/README.md).
    #[serde(default)]
    pub max_evaluations: Option<u32>,
}

impl SurfacePlan {
    /// The learner options of this plan's scans.
    pub(super) fn learner(&self, base: &LearnerOptions) -> LearnerOptions {
        let mut o = base.clone();
        if let Some(n) = self.max_evaluations {
            o.max_evaluations = n;
        }
        o
    }

    pub(super) fn key(&self) -> String {
        match self.band {
            Some((a, n)) => format!("{:?}-band{a}-{n}", self.surface),
            None => format!("{:?}", self.surface),
        }
    }
}

/// The whole reproduction (a JSON file of it may leave out fields: they keep [`Self::full`]'s).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReproduceConfig {
    /// Surfaces and what to scan on each.
    pub plans: Vec<SurfacePlan>,
    /// Simulation-only scans run at once.
    pub jobs: usize,
    /// Learner scans run at once.
    pub learner_jobs: usize,
    /// The table's quality threshold on the normalised MSE.
    pub nmse_threshold: f64,
    /// Re-run the compute-time scan alone (else its sweep run is used).
    pub comptime_rerun: bool,
    /// Plant.
    pub plant: PlantConfig,
    /// ESC.
    pub esc: EscConfig,
    /// Scan settings besides the scan time.
    pub scan: ScanConfig,
    /// Surface settings besides the kind.
    pub surface: SurfaceConfig,
    /// Learner session options (default: the server's, as in the paper).
    pub learner: LearnerOptions,
}

/// Every method the paper compares, in its figures' order.
pub const PAPER_METHODS: [Source; 9] = [
    Source::NONE,
    Source::PREVIOUS,
    Source::LINEAR,
    Source::SOD_SW,
    Source::SOD_EVOLVING,
    Source::SOD_CLUSTERED,
    Source::KRONECKER,
    Source::FITC,
    Source::SSGPR,
];

impl Default for ReproduceConfig {
    fn default() -> Self {
        Self::full()
    }
}

impl ReproduceConfig {
    /// The full reproduction: R1 at 5-40 min, both dips, every method; the whole R2 image, both
    /// dips, at 15-300 min without a learner and at 30-300 min with every GP method.
    pub fn full() -> Self {
        let r2_times: Vec<f64> = [15.0, 30.0, 45.0, 60.0, 90.0, 120.0, 180.0, 300.0]
            .iter()
            .map(|m| m * 60.0)
            .collect();
        Self {
            plans: vec![
                SurfacePlan {
                    surface: SurfaceKind::R1,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: PAPER_METHODS.to_vec(),
                    times_s: [5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0]
                        .iter()
                        .map(|m| m * 60.0)
                        .collect(),
                    comptime: true,
                    band: None,
                    // The paper measured R1 at 20 min.
                    comptime_at: vec![1200.0],
                    max_evaluations: None,
                },
                // R2 at full size for the sources without a learner (simulation only, cheap).
                SurfacePlan {
                    surface: SurfaceKind::R2,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: vec![Source::NONE, Source::PREVIOUS, Source::LINEAR],
                    times_s: r2_times.clone(),
                    comptime: false,
                    band: None,
                    comptime_at: vec![],
                    max_evaluations: None,
                },
                // The learner on the whole R2 image, every GP method. At n = 1000, m = 333 a FITC
                // NLML + gradient costs ~20 ms and SSGPR's ~50 ms, so the server's default budget
                // (100 evaluations a line) would make one 200-line scan 7-17 min of CPU; 20
                // evaluations, warm-started from the previous line's solution, keep the whole
                // sweep within an hour on two cores.
                SurfacePlan {
                    surface: SurfaceKind::R2,
                    dips: vec![Dip::Plus, Dip::Minus],
                    methods: PAPER_METHODS[3..].to_vec(),
                    times_s: vec![1800.0, 2700.0, 3600.0, 7200.0, 10800.0, 18000.0],
                    comptime: true,
                    band: None,
                    // The paper measured R2 at 180 min.
                    comptime_at: vec![10800.0],
                    max_evaluations: Some(20),
                },
            ],
            jobs: crate::run::cores(),
            learner_jobs: 1,
            // RMS error 0.34 mV on R1 (1.7 % of the dip width w = 20 mV).
            nmse_threshold: 1e-5,
            comptime_rerun: true,
            plant: PlantConfig::default(),
            esc: EscConfig::default(),
            scan: ScanConfig::default(),
            surface: SurfaceConfig::default(),
            learner: LearnerOptions::default(),
        }
    }

    /// A reduced reproduction for CI: R1, V+, the three sources without a learner at 5, 20 and
    /// 40 min and FITC at 20 min, with the full run's settings (a coarser ESC step, 20 samples a
    /// dither period, tips ESC alone at 40 min into losing the dip: it sits at its limit there).
    pub fn reduced() -> Self {
        let mut c = Self::full();
        c.plans = vec![
            SurfacePlan {
                surface: SurfaceKind::R1,
                dips: vec![Dip::Plus],
                methods: vec![Source::NONE, Source::PREVIOUS, Source::LINEAR],
                times_s: vec![300.0, 1200.0, 2400.0],
                comptime: false,
                band: None,
                comptime_at: vec![],
                max_evaluations: None,
            },
            // The learner is the cost (a debug build: ~30 s a scan): one scan, at 20 min.
            SurfacePlan {
                surface: SurfaceKind::R1,
                dips: vec![Dip::Plus],
                methods: vec![Source::FITC],
                times_s: vec![1200.0],
                comptime: true,
                band: None,
                comptime_at: vec![],
                max_evaluations: None,
            },
        ];
        c.comptime_rerun = false;
        c
    }
}

//! What the family benchmark scans: its command-line arguments, the seed lists they parse, and
//! the sources and number of scans they imply.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::esc::EscMismatch;
use crate::plant::Dip;
use crate::source::Source;
use crate::surface::SurfaceKind;

/// `sqdm-client family`: the benchmark in one command.
#[derive(clap::Args, Debug, Clone)]
pub struct FamilyArgs {
    /// Seeds of the random surfaces (and of the noise and the learner): `1-20`, `3,5,9-12`.
    #[arg(long, default_value = "1-8", value_parser = parse_seeds)]
    pub seeds: SeedList,
    /// Surfaces: `random` (one per seed), `r1`, `r2` (one case each, with the first seed).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "random")]
    pub surfaces: Vec<SurfaceKind>,
    /// Pixels per line and lines of the random surfaces.
    #[arg(long, default_value_t = 48)]
    pub pixels: usize,
    /// Dips: plus, minus.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "plus,minus")]
    pub dips: Vec<Dip>,
    /// Feedforward sources (any of `sqdm-client scan --ff`).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "previous,fitc,oracle"
    )]
    pub sources: Vec<Source>,
    /// A scan-time ladder, s (every time scanned). Absent = floors by bisection between
    /// --bounds to --tolerance.
    #[arg(long, value_delimiter = ',')]
    pub times: Option<Vec<f64>>,
    /// Bisection: lower and upper bound of the total scan time, s.
    #[arg(long, value_delimiter = ',', default_value = "30,960")]
    pub bounds: Vec<f64>,
    /// Bisection: the relative tolerance of a floor (0.05 = the floor is within 5 % of a
    /// failing time below it).
    #[arg(long, default_value_t = 0.05)]
    pub tolerance: f64,
    /// Normalised-MSE threshold of "good".
    #[arg(long, default_value_t = 1e-5)]
    pub threshold: f64,
    /// The source the others are compared with.
    #[arg(long, value_enum, default_value = "previous")]
    pub baseline: Source,
    /// Scans at once.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Scans not started after this many minutes are skipped (and counted in the summary).
    #[arg(long, default_value_t = 15.0)]
    pub max_minutes: f64,
    /// Learner gRPC URL; absent = one started in this process.
    #[arg(long, env = "SQDM_SERVER")]
    pub server: Option<String>,
    /// JSON overrides `{"plant":{..},"esc":{..},"scan":{..},"surface":{..},"learner":{..}}`.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Only re-summarise this CSV (from an earlier run) into --out; no scans.
    #[arg(long)]
    pub summarise: Option<PathBuf>,
    /// Output directory: family.csv, family.json, family.md, family-*.png.
    #[arg(long, default_value = "family-out")]
    pub out: PathBuf,
    /// Also write each scan's per-line record (lines.csv) under --out/scans/.
    #[arg(long)]
    pub per_line: bool,
    /// How the simulated ESC differs from what the learner is told, one dimension of the
    /// benchmark: `true` (as stated), `tau:F` (stated time constant = F x the true one),
    /// `slew:S` (integrator rate-limited to S V/s), `pole2:T` (a T s low-pass on the
    /// demodulated signal), `+`-joined for several; e.g. `true,tau:0.25,tau:4,slew:0.5`.
    #[arg(long, value_delimiter = ',', default_value = "true")]
    pub esc: Vec<EscMismatch>,
    /// The envelope a fed-forward value is held against: the range of the lines measured
    /// before it, widened on each side by that range's width and by at least this, V (the
    /// learner's derived envelope; 0.1 V = 5 dip widths, more than the surfaces' largest
    /// line-to-line change, 3 widths, plus the ESC's capture range, 2).
    #[arg(long, default_value_t = 0.1)]
    pub envelope_margin_v: f64,
    /// Rescans a line may have when the instrument sees the dip being lost (0 = the image is
    /// lost instead); a scan's time is then the time it took.
    #[arg(long, default_value_t = 0)]
    pub rescans: u32,
    /// Learner sources scan each line at the dwell the learner recommends (`scan --adaptive`),
    /// its limits around the dwell of the scan time tried; the others at a fixed speed.
    #[arg(long)]
    pub adaptive: bool,
    /// Adaptive: the feedforward error the ESC may be left with, mV (default 20).
    #[arg(long)]
    pub dwell_margin_mv: Option<f64>,
    /// Also scan each image's second dip with its first dip's map as the learner's prior
    /// (`both`: V+ primed by V-; `both-plus-first`: V- primed by V+), comma separated; learner
    /// sources only. The prior is the first dip's scan at its shortest good time.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub primed: Vec<crate::primed::PairOrder>,
    /// With --primed: also prime the second dip with the next seed's first dip (a wrong prior).
    #[arg(long)]
    pub wrong_prior: bool,
}

/// A list of seeds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeedList(pub Vec<u64>);

/// Parses `1-20`, `3,5,9-12`.
pub fn parse_seeds(s: &str) -> Result<SeedList, String> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("bad seed range `{part}` (e.g. 1-20 or 3,5,9-12)");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u64, u64) =
                    (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                if b < a || b - a > 100_000 {
                    return Err(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().map_err(|_| bad())?),
        }
    }
    if out.is_empty() {
        return Err("no seeds".into());
    }
    Ok(SeedList(out))
}

/// The sources scanned: `a.sources`, with the baseline first if it is not among them.
pub fn sources(a: &FamilyArgs) -> Vec<Source> {
    let mut sources = a.sources.clone();
    if !sources.contains(&a.baseline) {
        sources.insert(0, a.baseline);
    }
    sources
}

/// For the `k`th mismatch of `esc` and `src`: the earlier mismatch whose scans stand in for its
/// own, when `src` tells the learner nothing (so only the physical ESC matters) and an earlier
/// one has the same physical ESC.
pub fn stands_in(esc: &[EscMismatch], k: usize, src: Source) -> Option<usize> {
    if src.method().is_some() {
        return None;
    }
    let p = esc[k].physical();
    esc[..k].iter().position(|m| m.physical() == p)
}

/// Some source of `a` needs a learner.
pub fn needs_learner(a: &FamilyArgs) -> bool {
    sources(a).iter().any(|s| s.method().is_some())
}

/// Scans in the benchmark (with bisection an estimate: 15 per case and source).
pub fn len(a: &FamilyArgs) -> usize {
    let cases: usize = a
        .surfaces
        .iter()
        .map(|k| match k {
            SurfaceKind::Random => a.seeds.0.len(),
            _ => 1,
        })
        .sum();
    let per_case: usize = sources(a)
        .iter()
        .map(|&src| {
            (0..a.esc.len())
                .filter(|&k| stands_in(&a.esc, k, src).is_none())
                .count()
        })
        .sum();
    let learner_sources = sources(a).iter().filter(|s| s.method().is_some()).count();
    let random = a.surfaces.contains(&SurfaceKind::Random) && a.seeds.0.len() > 1;
    let primed_per_case = a.primed.len() * (1 + usize::from(a.wrong_prior && random));
    cases
        * (a.dips.len() * per_case + primed_per_case * learner_sources * a.esc.len())
        * a.times.as_ref().map_or(15, Vec::len)
}

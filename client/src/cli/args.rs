//! The command line: the subcommands and their arguments, and the settings the shared flags
//! make.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use sqdm_client::family::FamilyArgs;
use sqdm_client::learner::KernelForm;
use sqdm_client::plant::Dip;
use sqdm_client::run::Settings;
use sqdm_client::source::Source;
use sqdm_client::surface::MapFile;
use sqdm_client::surface::SurfaceKind;

#[derive(Parser)]
#[command(
    version,
    about = "Simulated scanning quantum dot microscope driving sqdm-learner"
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) cmd: Cmd,
}

#[derive(Subcommand)]
pub(crate) enum Cmd {
    /// One scan of a surface; writes images and a report.
    Scan(ScanArgs),
    /// MSE against scan time for several methods, surfaces and dips.
    Sweep(SweepArgs),
    /// N concurrent simulated microscopes against a learner for a bounded time.
    Load(LoadArgs),
    /// The paper's experiments: figures, CSV and the Markdown table under --out.
    Reproduce(ReproduceArgs),
    /// The family benchmark: seeded surfaces x dips x scan times x sources, against previous
    /// line and the oracle.
    Family(FamilyArgs),
}

#[derive(Args)]
pub(crate) struct ReproduceArgs {
    /// Output directory (figures/ and results/ are written below it).
    #[arg(long, default_value = "docs")]
    pub(crate) out: PathBuf,
    /// The reduced reproduction (R1 V+, four sources, three scan times; what CI runs).
    #[arg(long)]
    pub(crate) reduced: bool,
    /// JSON overrides of the reproduction config (fields of results/summary.json's `config`).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Also write every scan's images and report here.
    #[arg(long)]
    pub(crate) raw: Option<PathBuf>,
    /// Simulation-only scans at once (default: the config's, the number of cores).
    #[arg(long)]
    pub(crate) jobs: Option<usize>,
    /// Learner scans at once (default 1: they compete for the cores they are timed on).
    #[arg(long)]
    pub(crate) learner_jobs: Option<usize>,
    /// Only the plans of these surfaces, comma separated.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub(crate) only: Vec<SurfaceKind>,
    /// Keep the other surfaces' results already in --out (a reproduction run in parts).
    #[arg(long)]
    pub(crate) merge: bool,
    /// Only rebuild the table and plots from --out/results/summary.json (no scans).
    #[arg(long)]
    pub(crate) render_only: bool,
    /// The table's threshold on the normalised MSE (default 1e-5).
    #[arg(long)]
    pub(crate) threshold: Option<f64>,
}

/// Settings shared by `scan` and `sweep`.
#[derive(Args, Clone)]
pub(crate) struct Common {
    /// Learner gRPC URL; absent = a learner started inside this process on 127.0.0.1:0.
    #[arg(long, env = "SQDM_SERVER")]
    pub(crate) server: Option<String>,
    /// API key for creating the session, for a learner started with API keys.
    #[arg(long, env = "SQDM_API_KEY", hide_env_values = true)]
    pub(crate) api_key: Option<sqdm_learner::auth::Secret>,
    /// JSON file with overrides: {"plant": {..}, "esc": {..}, "scan": {..}, "surface": {..},
    /// "learner": {..}}
    /// (field names as in the report; missing fields keep their defaults).
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// PTCDA geometry (`Z x y z q`) for R1/R2; absent = the one bundled (client/data/ptcda.xyz).
    #[arg(long, env = "SQDM_PTCDA")]
    pub(crate) ptcda: Option<PathBuf>,
    /// Pixels per line and lines (overrides the surface's default size).
    #[arg(long)]
    pub(crate) pixels: Option<usize>,
    /// Scan a surface given as a file instead of `--surface`: `plus=PATH`, `minus=PATH` or
    /// `potential=PATH` (a bare PATH is a V+ map), `.gsf`, `.npy` or CSV, in volts; repeat for
    /// both dips. One dip's map moves the other with it; a potential map gives both.
    #[arg(long = "surface-file", value_name = "[KIND=]PATH")]
    pub(crate) surface_files: Vec<MapFile>,
    /// Pixel pitch, nm (both axes): the surface's, or a surface file's (.npy and CSV need it).
    #[arg(long)]
    pub(crate) pitch_nm: Option<f64>,
    /// Seed of the measurement noise, the random surface and the learner.
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// Simulation samples per dither period (40 = 1/1600 s steps at 40 Hz).
    #[arg(long)]
    pub(crate) samples_per_period: Option<u32>,
    /// Sleep so simulated time tracks wall-clock time.
    #[arg(long)]
    pub(crate) real_time: bool,
    /// The learner's kernel form (overrides the config's `learner.kernel`).
    #[arg(long, value_enum)]
    pub(crate) kernel: Option<KernelForm>,
}

#[derive(Args)]
pub(crate) struct ScanArgs {
    /// Surface.
    #[arg(long, value_enum, default_value = "r1")]
    pub(crate) surface: SurfaceKind,
    /// Dip: minus (V-) or plus (V+).
    #[arg(long, value_enum, default_value = "plus")]
    pub(crate) dip: Dip,
    /// Both dips with one learner: `both` scans V- then V+ with the second session primed by
    /// the first's scan; `both-plus-first` the other order. Each dip's outputs go to
    /// `--out/<vminus|vplus>/`. Needs a learner source.
    #[arg(long, value_enum, conflicts_with = "live")]
    pub(crate) dips: Option<sqdm_client::primed::PairOrder>,
    /// Total scan time of the image, s.
    #[arg(long, default_value_t = 1200.0)]
    pub(crate) scan_time: f64,
    /// Feedforward source. The default, `robust-pixel`, had the largest speed-up over the
    /// previous line of the learner sources on the 48 px family of docs/results/pixelwise
    /// (FITC under the server's feedforward policy, streamed pixel by pixel). The paper's
    /// method is `--ff fitc`.
    #[arg(long, value_enum, default_value = "robust-pixel")]
    pub(crate) ff: Source,
    /// Output directory.
    #[arg(long, default_value = "scan-out")]
    pub(crate) out: PathBuf,
    /// Watch the scan in a browser: prints the embedded learner's live page and keeps its HTTP
    /// side up after the scan (and the session open) until Ctrl-C.
    #[arg(long, conflicts_with = "server")]
    pub(crate) live: bool,
    /// Leave the learner session open when the scan ends (its views and live page stay; the
    /// server evicts it once idle for its session TTL).
    #[arg(long)]
    pub(crate) keep_session: bool,
    /// How the simulated ESC differs from what the learner is told: `tau:F` (stated time
    /// constant F x the true one), `slew:S` (rate limit, V/s), `pole2:T` (a T s low-pass on the
    /// demodulated signal), `+`-joined; absent = the config's (as stated by default).
    #[arg(long)]
    pub(crate) esc: Option<sqdm_client::esc::EscMismatch>,
    #[command(flatten)]
    pub(crate) speed: Speed,
    #[command(flatten)]
    pub(crate) common: Common,
}

/// Line speed: rescans of lost lines and the adaptive dwell.
#[derive(Args, Clone, Debug)]
pub(crate) struct Speed {
    /// Rescans a line may have when the instrument sees the dip being lost (its observed depth),
    /// each at twice the dwell; 0 = the image is lost instead (a fixed-speed scan as the
    /// paper's).
    #[arg(long, default_value_t = 3)]
    pub(crate) rescans: u32,
    /// Scan each line at the dwell the learner recommends (from its variance, the predicted
    /// line-to-line change and the ESC's tracking margin), within --min-dwell-ms and
    /// --max-dwell-ms; --scan-time sets the fixed dwell the limits default around.
    #[arg(long)]
    pub(crate) adaptive: bool,
    /// Shortest pixel dwell of an adaptive scan, ms (default: the fixed dwell / 8).
    #[arg(long)]
    pub(crate) min_dwell_ms: Option<f64>,
    /// Longest, ms (default: the fixed dwell x 4).
    #[arg(long)]
    pub(crate) max_dwell_ms: Option<f64>,
    /// The feedforward error the ESC may be left with, mV (the quality goal: smaller is
    /// slower and better; default 20, one dip width).
    #[arg(long)]
    pub(crate) dwell_margin_mv: Option<f64>,
}

impl Speed {
    /// Applies the flags over a scan config and the learner options.
    pub(crate) fn apply(
        &self,
        scan: &mut sqdm_client::scan::ScanConfig,
        learner: &mut sqdm_client::learner::LearnerOptions,
    ) {
        scan.max_rescans = self.rescans;
        scan.adaptive |= self.adaptive;
        if let Some(v) = self.min_dwell_ms {
            scan.min_pixel_dwell_s = v * 1e-3;
        }
        if let Some(v) = self.max_dwell_ms {
            scan.max_pixel_dwell_s = v * 1e-3;
        }
        if let Some(v) = self.dwell_margin_mv {
            learner.dwell_margin_v = v * 1e-3;
        }
    }
}

#[derive(Args)]
pub(crate) struct SweepArgs {
    /// Feedforward sources, comma separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "none,previous,linear,fitc"
    )]
    pub(crate) methods: Vec<Source>,
    /// Surfaces, comma separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "r1")]
    pub(crate) surfaces: Vec<SurfaceKind>,
    /// Dips, comma separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "plus,minus")]
    pub(crate) dips: Vec<Dip>,
    /// Scan times, s, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "120,240,480,720,1200,2400"
    )]
    pub(crate) times: Vec<f64>,
    /// Scans run at once; absent = the number of cores.
    #[arg(long)]
    pub(crate) jobs: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "sweep-out")]
    pub(crate) out: PathBuf,
    #[command(flatten)]
    pub(crate) common: Common,
}

#[derive(Args)]
pub(crate) struct LoadArgs {
    /// Learner gRPC URL; absent = a learner started inside this process.
    #[arg(long, env = "SQDM_SERVER")]
    pub(crate) server: Option<String>,
    /// Allow a non-loopback server.
    #[arg(long)]
    pub(crate) allow_remote: bool,
    /// Concurrent microscopes.
    #[arg(long, default_value_t = 4)]
    pub(crate) microscopes: usize,
    /// Run time, s.
    #[arg(long, default_value_t = 10.0)]
    pub(crate) duration: f64,
    /// Time between lines of one microscope, s (the budget is half unless --budget).
    #[arg(long, default_value_t = 1.0)]
    pub(crate) line_period: f64,
    /// Pixels per line (and lines).
    #[arg(long, default_value_t = 32)]
    pub(crate) pixels: usize,
    /// R1- or R2-like size and line period (overrides --pixels and --line-period): r1 = 63 px,
    /// 4.76 s lines (a 5 min image); r2 = 200 px, 13.5 s lines (45 min).
    #[arg(long, value_enum)]
    pub(crate) preset: Option<sqdm_client::load::Preset>,
    /// Fit budget per line, s (default: half the line period).
    #[arg(long)]
    pub(crate) budget: Option<f64>,
    /// CG evaluations per fit (default: the server's, 100).
    #[arg(long, default_value_t = 0)]
    pub(crate) max_evaluations: u32,
    /// The server's HTTP address (host:port), to report its CPU per line from /metrics;
    /// defaults to the in-process learner's.
    #[arg(long)]
    pub(crate) metrics_addr: Option<std::net::SocketAddr>,
    /// Lines at the start of each image sent every min(budget, 1 s), not counted (default:
    /// 5 with --preset, the active set, else 0).
    #[arg(long)]
    pub(crate) warmup_lines: Option<usize>,
    /// Learner method.
    #[arg(long, value_enum, default_value = "fitc")]
    pub(crate) method: Source,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub(crate) seed: u64,
    /// Write the report as JSON here too.
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// How many microscopes (the first ones) stream their counted lines as pixel chunks.
    #[arg(long, default_value_t = 0)]
    pub(crate) pixel_microscopes: usize,
    /// Pixels per chunk of a pixel-streaming microscope.
    #[arg(long, default_value_t = 20)]
    pub(crate) pixel_chunk: usize,
    /// Microscope 0 drops its stream this many seconds after the start (mid-line if it streams
    /// pixels) and resumes --disconnect-for seconds later.
    #[arg(long)]
    pub(crate) disconnect_at: Option<f64>,
    /// How long the dropped stream stays away, s.
    #[arg(long, default_value_t = 5.0)]
    pub(crate) disconnect_for: f64,
    /// Append one JSON record per counted line, error and resume to this file (Unix times).
    #[arg(long)]
    pub(crate) events: Option<PathBuf>,
    /// Lines per image (default: as many as pixels per line): each image ends after this many
    /// lines, its session closes and a new one starts, at the same line period, so a long run
    /// at R2 speed sees many whole images.
    #[arg(long)]
    pub(crate) image_lines: Option<usize>,
    /// Start microscope i i/N of an image's scan time after the first, so images end spread
    /// over time instead of all at once.
    #[arg(long)]
    pub(crate) stagger: bool,
}

impl Common {
    /// The `--config` file's settings with the flags applied over them.
    pub(crate) fn settings(&self) -> anyhow::Result<Settings> {
        let mut o = match &self.config {
            Some(p) => Settings::read(p)?,
            None => Settings::default(),
        };
        if let Some(n) = self.samples_per_period {
            o.esc.samples_per_period = n;
        }
        if self.ptcda.is_some() {
            o.surface.ptcda_path = self.ptcda.clone();
        }
        if self.pixels.is_some() {
            o.surface.pixels_x = self.pixels;
            o.surface.pixels_y = self.pixels;
        }
        if !self.surface_files.is_empty() {
            o.surface.maps = self.surface_files.clone();
        }
        if self.pitch_nm.is_some() {
            o.surface.pitch_nm = self.pitch_nm;
        }
        if self.kernel.is_some() {
            o.learner.kernel = self.kernel;
        }
        o.learner.access.api_key.clone_from(&self.api_key);
        o.scan.seed = self.seed;
        o.scan.real_time |= self.real_time;
        if self.config.is_none() {
            o.surface.seed = self.seed;
        }
        Ok(o)
    }
}

//! The `sqdm-client` binary: simulated SQDM scans against the learner, sweeps, a load test.
// `!(x > 0.0)` rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Deserialize;
use sqdm_client::esc::EscConfig;
use sqdm_client::image::{Series, save_log_plot};
use sqdm_client::learner::{LearnerOptions, Source};
use sqdm_client::load::{LoadConfig, check_loopback};
use sqdm_client::plant::{Dip, PlantConfig};
use sqdm_client::run::{Job, connect, run_job, start_local_learner, write_outputs};
use sqdm_client::scan::ScanConfig;
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

#[derive(Parser)]
#[command(
    version,
    about = "Simulated scanning quantum dot microscope driving sqdm-learner"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// One scan of a surface; writes images and a report.
    Scan(ScanArgs),
    /// MSE against scan time for several methods, surfaces and dips.
    Sweep(SweepArgs),
    /// N concurrent simulated microscopes against a learner for a bounded time.
    Load(LoadArgs),
    /// The paper's experiments: figures, CSV and the Markdown table under --out.
    Reproduce(ReproduceArgs),
}

#[derive(Args)]
struct ReproduceArgs {
    /// Output directory (figures/ and results/ are written below it).
    #[arg(long, default_value = "docs")]
    out: PathBuf,
    /// The reduced reproduction (R1 V+, four sources, three scan times; what CI runs).
    #[arg(long)]
    reduced: bool,
    /// JSON overrides of the reproduction config (fields of results/summary.json's `config`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also write every scan's images and report here.
    #[arg(long)]
    raw: Option<PathBuf>,
    /// Simulation-only scans at once (default: the config's, the number of cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Learner scans at once (default 1: they compete for the cores they are timed on).
    #[arg(long)]
    learner_jobs: Option<usize>,
    /// Only the plans of these surfaces (r1, r2), comma separated.
    #[arg(long, value_delimiter = ',', value_parser = parse_surface)]
    only: Vec<SurfaceKind>,
    /// Keep the other surfaces' results already in --out (a reproduction run in parts).
    #[arg(long)]
    merge: bool,
    /// Only rebuild the table and plots from --out/results/summary.json (no scans).
    #[arg(long)]
    render_only: bool,
    /// The table's threshold on the normalised MSE (default 1e-5).
    #[arg(long)]
    threshold: Option<f64>,
}

/// Settings shared by `scan` and `sweep`.
#[derive(Args, Clone)]
struct Common {
    /// Learner gRPC URL; absent = a learner started inside this process on 127.0.0.1:0.
    #[arg(long, env = "SQDM_SERVER")]
    server: Option<String>,
    /// JSON file with overrides: {"plant": {..}, "esc": {..}, "scan": {..}, "surface": {..},
    /// "learner": {..}}
    /// (field names as in the report; missing fields keep their defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// PTCDA geometry (`Z x y z q`) for R1/R2; absent = the one bundled (client/data/ptcda.xyz).
    #[arg(long, env = "SQDM_PTCDA")]
    ptcda: Option<PathBuf>,
    /// Pixels per line and lines (overrides the surface's default size).
    #[arg(long)]
    pixels: Option<usize>,
    /// Seed of the measurement noise, the random surface and the learner.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulation samples per dither period (40 = 1/1600 s steps at 40 Hz).
    #[arg(long)]
    samples_per_period: Option<u32>,
    /// Sleep so simulated time tracks wall-clock time.
    #[arg(long)]
    real_time: bool,
}

#[derive(Args)]
struct ScanArgs {
    /// Surface: r1, r2 or random.
    #[arg(long, default_value = "r1", value_parser = parse_surface)]
    surface: SurfaceKind,
    /// Dip: minus (V-) or plus (V+).
    #[arg(long, default_value = "plus", value_parser = parse_dip)]
    dip: Dip,
    /// Total scan time of the image, s.
    #[arg(long, default_value_t = 1200.0)]
    scan_time: f64,
    /// Feedforward: none, previous, linear, fitc, ssgpr, exact, sod-sw, sod-evolving,
    /// sod-clustered, kronecker.
    #[arg(long, default_value = "fitc")]
    ff: Source,
    /// Output directory.
    #[arg(long, default_value = "scan-out")]
    out: PathBuf,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct SweepArgs {
    /// Feedforward sources, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "none,previous,linear,fitc"
    )]
    methods: Vec<Source>,
    /// Surfaces, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "r1", value_parser = parse_surface)]
    surfaces: Vec<SurfaceKind>,
    /// Dips, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "plus,minus", value_parser = parse_dip)]
    dips: Vec<Dip>,
    /// Scan times, s, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "120,240,480,720,1200,2400"
    )]
    times: Vec<f64>,
    /// Scans run at once; absent = the number of cores.
    #[arg(long)]
    jobs: Option<usize>,
    /// Output directory.
    #[arg(long, default_value = "sweep-out")]
    out: PathBuf,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct LoadArgs {
    /// Learner gRPC URL; absent = a learner started inside this process.
    #[arg(long, env = "SQDM_SERVER")]
    server: Option<String>,
    /// Allow a non-loopback server.
    #[arg(long)]
    allow_remote: bool,
    /// Concurrent microscopes.
    #[arg(long, default_value_t = 4)]
    microscopes: usize,
    /// Run time, s.
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Time between lines of one microscope, s (the budget is half).
    #[arg(long, default_value_t = 1.0)]
    line_period: f64,
    /// Pixels per line (and lines).
    #[arg(long, default_value_t = 32)]
    pixels: usize,
    /// Learner method.
    #[arg(long, default_value = "fitc")]
    method: String,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the report as JSON here too.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn parse_surface(s: &str) -> Result<SurfaceKind, String> {
    match s {
        "r1" => Ok(SurfaceKind::R1),
        "r2" => Ok(SurfaceKind::R2),
        "random" => Ok(SurfaceKind::Random),
        _ => Err(format!("unknown surface `{s}` (r1, r2, random)")),
    }
}

fn parse_dip(s: &str) -> Result<Dip, String> {
    match s {
        "minus" | "v-" | "V-" | "vminus" => Ok(Dip::Minus),
        "plus" | "v+" | "V+" | "vplus" => Ok(Dip::Plus),
        _ => Err(format!("unknown dip `{s}` (minus, plus)")),
    }
}

#[derive(Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
struct Overrides {
    plant: PlantConfig,
    esc: EscConfig,
    scan: ScanConfig,
    surface: SurfaceConfig,
    learner: LearnerOptions,
}

impl Common {
    fn overrides(&self) -> anyhow::Result<Overrides> {
        let mut o = match &self.config {
            Some(p) => serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("parsing {}", p.display()))?,
            None => Overrides::default(),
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
        o.scan.seed = self.seed;
        o.scan.real_time |= self.real_time;
        if self.config.is_none() {
            o.surface.seed = self.seed;
        }
        Ok(o)
    }

    fn surface(&self, o: &Overrides, kind: SurfaceKind) -> anyhow::Result<Surface> {
        let cfg = SurfaceConfig {
            kind,
            ..o.surface.clone()
        };
        Ok(Surface::build(&cfg, &o.plant)?)
    }
}

/// The learner the sources talk to: a URL, or one started here (kept alive by the guard).
async fn learner(
    server: &Option<String>,
    needed: bool,
) -> anyhow::Result<(
    Option<sqdm_learner::proto::learner_client::LearnerClient<tonic::transport::Channel>>,
    Option<sqdm_learner::server::RunningServer>,
)> {
    if !needed {
        return Ok((None, None));
    }
    match server {
        Some(url) => Ok((Some(connect(url).await?), None)),
        None => {
            let s = start_local_learner().await?;
            let c = connect(&format!("http://{}", s.grpc_addr)).await?;
            eprintln!(
                "learner started in-process: gRPC {} HTTP http://{}",
                s.grpc_addr, s.http_addr
            );
            Ok((Some(c), Some(s)))
        }
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Scan(a) => scan(a).await,
        Cmd::Sweep(a) => sweep(a).await,
        Cmd::Load(a) => load(a).await,
        Cmd::Reproduce(a) => reproduce(a).await,
    }
}

async fn reproduce(a: ReproduceArgs) -> anyhow::Result<()> {
    use sqdm_client::reproduce::{ReproduceConfig, render, run};
    if a.render_only {
        let s = render(&a.out, a.threshold)?;
        print!("{}", sqdm_client::reproduce::markdown(&s));
        return Ok(());
    }
    let mut cfg = match (&a.config, a.reduced) {
        (Some(p), _) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
        )
        .with_context(|| format!("parsing {}", p.display()))?,
        (None, true) => ReproduceConfig::reduced(),
        (None, false) => ReproduceConfig::full(),
    };
    if let Some(j) = a.jobs {
        cfg.jobs = j;
    }
    if let Some(j) = a.learner_jobs {
        cfg.learner_jobs = j;
    }
    if let Some(t) = a.threshold {
        cfg.nmse_threshold = t;
    }
    if !a.only.is_empty() {
        cfg.plans.retain(|p| a.only.contains(&p.surface));
    }
    let s = run(&cfg, &a.out, a.raw.as_deref(), a.merge).await?;
    print!("{}", sqdm_client::reproduce::markdown(&s));
    println!(
        "wrote {}/figures and {}/results in {:.0} s",
        a.out.display(),
        a.out.display(),
        s.elapsed_s
    );
    Ok(())
}

async fn scan(a: ScanArgs) -> anyhow::Result<()> {
    let o = a.common.overrides()?;
    let surface = Arc::new(a.common.surface(&o, a.surface)?);
    let (client, guard) = learner(&a.common.server, a.ff.method().is_some()).await?;
    let job = Job {
        dip: a.dip,
        source: a.ff,
        plant: o.plant.clone(),
        esc: o.esc.clone(),
        scan: ScanConfig {
            scan_time_s: a.scan_time,
            ..o.scan.clone()
        },
        learner: o.learner.clone(),
    };
    let bar = ProgressBar::new(surface.grid.height as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} lines {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(format!("{} {} {}", surface.name, a.dip.tag(), a.ff));
    let b = bar.clone();
    let (report, outcome) = run_job(surface.clone(), job, client, move |d, _| {
        b.set_position(d as u64)
    })
    .await?;
    bar.finish();
    write_outputs(&a.out, &surface, &report, &outcome)?;
    surface.save_json(&a.out.join("surface.json"))?;
    match (&report.aborted, report.mse_mv2) {
        (Some(ab), _) => println!(
            "ABORTED at line {} pixel {} (t = {:.1} s, |error| = {:.1} mV)",
            ab.line,
            ab.pixel,
            ab.time_s,
            ab.error_v * 1e3
        ),
        (None, Some(m)) => println!(
            "completed: MSE {:.4} mV^2, normalised MSE {:.3e}",
            m,
            report.nmse.unwrap_or(0.0)
        ),
        _ => {}
    }
    if let Some(s) = &report.learner_summary {
        println!(
            "learner: mean compute {:.3} s/line (max {:.3} s) of {:.2} s backward scan ({:.1} %); refined {} provisional {} fallback {}",
            s.mean_compute_s,
            s.max_compute_s,
            s.budget_s,
            100.0 * s.mean_fraction_of_budget,
            s.refined,
            s.provisional,
            s.fallback
        );
    }
    println!("wrote {}", a.out.display());
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

async fn sweep(a: SweepArgs) -> anyhow::Result<()> {
    let o = a.common.overrides()?;
    std::fs::create_dir_all(&a.out)?;
    let needs = a.methods.iter().any(|m| m.method().is_some());
    let (client, guard) = learner(&a.common.server, needs).await?;
    let mut surfaces = BTreeMap::new();
    for &k in &a.surfaces {
        surfaces.insert(format!("{k:?}"), Arc::new(a.common.surface(&o, k)?));
    }
    let jobs = a
        .jobs
        .unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
        .max(1);
    let sem = Arc::new(tokio::sync::Semaphore::new(jobs));
    let total = surfaces.len() * a.dips.len() * a.methods.len() * a.times.len();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("sweep [{bar:40}] {pos}/{len} scans {elapsed_precise} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut tasks = Vec::new();
    for s in surfaces.values() {
        for &dip in &a.dips {
            for &m in &a.methods {
                for &t in &a.times {
                    let (s, sem, client, bar) =
                        (s.clone(), sem.clone(), client.clone(), bar.clone());
                    let job = Job {
                        dip,
                        source: m,
                        plant: o.plant.clone(),
                        esc: o.esc.clone(),
                        scan: ScanConfig {
                            scan_time_s: t,
                            ..o.scan.clone()
                        },
                        learner: o.learner.clone(),
                    };
                    let out = a.out.join(format!("{}-{}-{}-{}", s.name, dip.tag(), m, t));
                    tasks.push(tokio::spawn(async move {
                        let _permit = sem.acquire_owned().await?;
                        let r = run_job(
                            s.clone(),
                            job,
                            client.filter(|_| m.method().is_some()),
                            |_, _| {},
                        )
                        .await;
                        bar.inc(1);
                        let (report, outcome) = r?;
                        write_outputs(&out, &s, &report, &outcome)?;
                        anyhow::Ok(report)
                    }));
                }
            }
        }
    }
    let mut reports = Vec::new();
    for t in tasks {
        match t.await? {
            Ok(r) => reports.push(r),
            Err(e) => eprintln!("a scan failed: {e:#}"),
        }
    }
    bar.finish();
    let mut f = std::io::BufWriter::new(std::fs::File::create(a.out.join("sweep.csv"))?);
    writeln!(
        f,
        "surface,dip,method,scan_time_s,completed,abort_line,abort_pixel,mse_mv2,nmse,mean_compute_s,budget_s"
    )?;
    reports.sort_by(|x, y| {
        (&x.surface, x.dip.tag(), &x.method)
            .cmp(&(&y.surface, y.dip.tag(), &y.method))
            .then(x.scan.scan_time_s.total_cmp(&y.scan.scan_time_s))
    });
    for r in &reports {
        let o = |v: Option<f64>| v.map(|v| format!("{v:.6e}")).unwrap_or_default();
        writeln!(
            f,
            "{},{},{},{},{},{},{},{},{},{},{}",
            r.surface,
            r.dip.tag(),
            r.method,
            r.scan.scan_time_s,
            r.completed,
            r.aborted
                .as_ref()
                .map(|a| a.line.to_string())
                .unwrap_or_default(),
            r.aborted
                .as_ref()
                .map(|a| a.pixel.to_string())
                .unwrap_or_default(),
            o(r.mse_mv2),
            o(r.nmse),
            o(r.learner_summary.as_ref().map(|s| s.mean_compute_s)),
            r.timing.backward_s,
        )?;
    }
    f.flush()?;
    for s in surfaces.values() {
        for &dip in &a.dips {
            let series: Vec<Series> = a
                .methods
                .iter()
                .map(|m| Series {
                    name: m.name().to_string(),
                    points: reports
                        .iter()
                        .filter(|r| r.surface == s.name && r.dip == dip && r.method == m.name())
                        .map(|r| (r.scan.scan_time_s / 60.0, r.mse_mv2))
                        .collect(),
                })
                .collect();
            let name = match dip {
                Dip::Minus => "V-",
                Dip::Plus => "V+",
            };
            let path = a.out.join(format!("mse-{}-{}.png", s.name, dip.tag()));
            save_log_plot(
                &path,
                &format!("{} {name}: MSE against scan time", s.name),
                "scan time (min)",
                "MSE (mV^2), log scale; missing = aborted",
                &series,
            )?;
        }
    }
    print_sweep(&reports);
    println!("wrote {}", a.out.display());
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

fn print_sweep(reports: &[sqdm_client::report::Report]) {
    for r in reports {
        println!(
            "{:<10} {:<7} {:<13} T={:>7.0} s  {}",
            r.surface,
            r.dip.tag(),
            r.method,
            r.scan.scan_time_s,
            match (&r.aborted, r.mse_mv2) {
                (Some(a), _) => format!("aborted at line {} pixel {}", a.line, a.pixel),
                (None, Some(m)) => format!("MSE {m:.4} mV^2  nMSE {:.2e}", r.nmse.unwrap_or(0.0)),
                _ => "incomplete".into(),
            }
        );
    }
}

async fn load(a: LoadArgs) -> anyhow::Result<()> {
    if let Some(url) = &a.server {
        check_loopback(url, a.allow_remote).map_err(anyhow::Error::msg)?;
    }
    if a.microscopes == 0 || !(a.duration > 0.0) || !(a.line_period > 0.0) {
        bail!("--microscopes, --duration and --line-period must be > 0");
    }
    let (client, guard) = learner(&a.server, true).await?;
    let client = client.context("no learner")?;
    let cfg = LoadConfig {
        microscopes: a.microscopes,
        duration_s: a.duration,
        line_period_s: a.line_period,
        pixels: a.pixels,
        method: a.method.clone(),
        seed: a.seed,
        ..Default::default()
    };
    let r = sqdm_client::load::run(client, cfg)
        .await
        .map_err(anyhow::Error::msg)?;
    println!(
        "{} microscopes, {:.1} s: {} lines ({:.2} lines/s), provisional p50/p99/max {:.1}/{:.1}/{:.1} ms, refined {:.1}/{:.1}/{:.1} ms, deadlines missed {}, errors {}",
        r.config.microscopes,
        r.elapsed_s,
        r.lines,
        r.lines_per_second,
        r.provisional_ms[0],
        r.provisional_ms[1],
        r.provisional_ms[2],
        r.refined_ms[0],
        r.refined_ms[1],
        r.refined_ms[2],
        r.deadlines_missed,
        r.errors
    );
    for e in &r.error_samples {
        println!("  error: {e}");
    }
    if let Some(p) = &a.out {
        write_json(p, &r)?;
    }
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

fn write_json(p: &Path, v: &impl serde::Serialize) -> anyhow::Result<()> {
    std::fs::write(p, serde_json::to_vec_pretty(v)?)?;
    Ok(())
}

//! The `sqdm-client` binary: simulated SQDM scans against the learner, sweeps, a load test, the
//! paper's reproduction. Arguments and printing only: the work is in the library.
// `!(x > 0.0)` rejects NaN as well as non-positive values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use sqdm_client::error::write_json;
use sqdm_client::family::{self, FamilyArgs};
use sqdm_client::learner::{KernelForm, LearnerClient};
use sqdm_client::load::{LoadConfig, check_loopback};
use sqdm_client::plant::Dip;
use sqdm_client::reproduce::ReproduceConfig;
use sqdm_client::run::{Job, Settings, jobs_or_cores, local_learner, run_job, write_outputs};
use sqdm_client::scan::ScanConfig;
use sqdm_client::source::Source;
use sqdm_client::surface::MapFile;
use sqdm_client::surface::SurfaceKind;
use sqdm_client::sweep::SweepConfig;
use sqdm_learner::server::RunningServer;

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
    /// The family benchmark: seeded surfaces x dips x scan times x sources, against previous
    /// line and the oracle.
    Family(FamilyArgs),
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
    /// Only the plans of these surfaces, comma separated.
    #[arg(long, value_enum, value_delimiter = ',')]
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
    /// API key for creating the session, for a learner started with API keys.
    #[arg(long, env = "SQDM_API_KEY", hide_env_values = true)]
    api_key: Option<sqdm_learner::auth::Secret>,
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
    /// Scan a surface given as a file instead of `--surface`: `plus=PATH`, `minus=PATH` or
    /// `potential=PATH` (a bare PATH is a V+ map), `.gsf`, `.npy` or CSV, in volts; repeat for
    /// both dips. One dip's map moves the other with it; a potential map gives both.
    #[arg(long = "surface-file", value_name = "[KIND=]PATH")]
    surface_files: Vec<MapFile>,
    /// Pixel pitch, nm (both axes): the surface's, or a surface file's (.npy and CSV need it).
    #[arg(long)]
    pitch_nm: Option<f64>,
    /// Seed of the measurement noise, the random surface and the learner.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Simulation samples per dither period (40 = 1/1600 s steps at 40 Hz).
    #[arg(long)]
    samples_per_period: Option<u32>,
    /// Sleep so simulated time tracks wall-clock time.
    #[arg(long)]
    real_time: bool,
    /// The learner's kernel form (overrides the config's `learner.kernel`).
    #[arg(long, value_enum)]
    kernel: Option<KernelForm>,
}

#[derive(Args)]
struct ScanArgs {
    /// Surface.
    #[arg(long, value_enum, default_value = "r1")]
    surface: SurfaceKind,
    /// Dip: minus (V-) or plus (V+).
    #[arg(long, value_enum, default_value = "plus")]
    dip: Dip,
    /// Total scan time of the image, s.
    #[arg(long, default_value_t = 1200.0)]
    scan_time: f64,
    /// Feedforward source.
    #[arg(long, value_enum, default_value = "fitc")]
    ff: Source,
    /// Output directory.
    #[arg(long, default_value = "scan-out")]
    out: PathBuf,
    /// Watch the scan in a browser: prints the embedded learner's live page and keeps its HTTP
    /// side up after the scan (and the session open) until Ctrl-C.
    #[arg(long, conflicts_with = "server")]
    live: bool,
    /// Leave the learner session open when the scan ends (its views and live page stay; the
    /// server evicts it once idle for its session TTL).
    #[arg(long)]
    keep_session: bool,
    /// How the simulated ESC differs from what the learner is told: `tau:F` (stated time
    /// constant F x the true one), `slew:S` (rate limit, V/s), `pole2:T` (a T s low-pass on the
    /// demodulated signal), `+`-joined; absent = the config's (as stated by default).
    #[arg(long)]
    esc: Option<sqdm_client::esc::EscMismatch>,
    #[command(flatten)]
    common: Common,
}

#[derive(Args)]
struct SweepArgs {
    /// Feedforward sources, comma separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "none,previous,linear,fitc"
    )]
    methods: Vec<Source>,
    /// Surfaces, comma separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "r1")]
    surfaces: Vec<SurfaceKind>,
    /// Dips, comma separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "plus,minus")]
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
    /// Time between lines of one microscope, s (the budget is half unless --budget).
    #[arg(long, default_value_t = 1.0)]
    line_period: f64,
    /// Pixels per line (and lines).
    #[arg(long, default_value_t = 32)]
    pixels: usize,
    /// R1- or R2-like size and line period (overrides --pixels and --line-period): r1 = 63 px,
    /// 4.76 s lines (a 5 min image); r2 = 200 px, 13.5 s lines (45 min).
    #[arg(long, value_enum)]
    preset: Option<sqdm_client::load::Preset>,
    /// Fit budget per line, s (default: half the line period).
    #[arg(long)]
    budget: Option<f64>,
    /// CG evaluations per fit (default: the server's, 100).
    #[arg(long, default_value_t = 0)]
    max_evaluations: u32,
    /// The server's HTTP address (host:port), to report its CPU per line from /metrics;
    /// defaults to the in-process learner's.
    #[arg(long)]
    metrics_addr: Option<std::net::SocketAddr>,
    /// Lines at the start of each image sent every min(budget, 1 s), not counted (default:
    /// 5 with --preset, the active set, else 0).
    #[arg(long)]
    warmup_lines: Option<usize>,
    /// Learner method.
    #[arg(long, value_enum, default_value = "fitc")]
    method: Source,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write the report as JSON here too.
    #[arg(long)]
    out: Option<PathBuf>,
    /// How many microscopes (the first ones) stream their counted lines as pixel chunks.
    #[arg(long, default_value_t = 0)]
    pixel_microscopes: usize,
    /// Pixels per chunk of a pixel-streaming microscope.
    #[arg(long, default_value_t = 20)]
    pixel_chunk: usize,
    /// Microscope 0 drops its stream this many seconds after the start (mid-line if it streams
    /// pixels) and resumes --disconnect-for seconds later.
    #[arg(long)]
    disconnect_at: Option<f64>,
    /// How long the dropped stream stays away, s.
    #[arg(long, default_value_t = 5.0)]
    disconnect_for: f64,
    /// Append one JSON record per counted line, error and resume to this file (Unix times).
    #[arg(long)]
    events: Option<PathBuf>,
}

impl Common {
    /// The `--config` file's settings with the flags applied over them.
    fn settings(&self) -> anyhow::Result<Settings> {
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

/// The learner the sources talk to: a URL, or one started here (kept alive by the guard).
async fn learner(
    server: &Option<String>,
    needed: bool,
) -> anyhow::Result<(Option<LearnerClient>, Option<RunningServer>)> {
    if !needed {
        return Ok((None, None));
    }
    match server {
        Some(url) => Ok((Some(sqdm_learner_client::connect(url).await?), None)),
        None => {
            let (s, c) = local_learner().await?;
            eprintln!(
                "learner started in-process: gRPC {} HTTP http://{}",
                s.grpc_addr, s.http_addr
            );
            Ok((Some(c), Some(s)))
        }
    }
}

/// Prints the live page of the scan's session as soon as the embedded learner has it.
async fn announce_live_page(svc: sqdm_learner::service::Service, http: std::net::SocketAddr) {
    eprintln!("live view of all sessions: http://{http}/v1/live");
    let mut tick = tokio::time::interval(std::time::Duration::from_millis(50));
    loop {
        tick.tick().await;
        if let Some(i) = svc.infos().first() {
            eprintln!(
                "live view of this scan: http://{http}/v1/sessions/{}/live",
                i.session_id
            );
            return;
        }
    }
}

fn bar(len: usize, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

#[tokio::main]
async fn main() -> std::process::ExitCode {
    match run().await {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", sqdm_learner::cli::describe(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}

async fn run() -> anyhow::Result<()> {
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
        Cmd::Family(a) => family(a).await,
    }
}

async fn family(a: FamilyArgs) -> anyhow::Result<()> {
    if let Some(csv) = &a.summarise {
        let s = family::resummarise(&a, csv)?;
        print!(
            "{}\n{}\n{}",
            family::markdown(&s),
            family::esc_table(&s),
            family::case_table(&s)
        );
        return Ok(());
    }
    let (client, guard) = learner(&a.server, family::needs_learner(&a)).await?;
    let bar = bar(
        family::len(&a),
        "family [{bar:40}] {pos}/{len} scans {elapsed_precise} eta {eta} {msg}",
    );
    let b = bar.clone();
    let done = family::run(&a, client, move || b.inc(1)).await?;
    bar.finish();
    for e in &done.failures {
        eprintln!("a scan failed: {e}");
    }
    let s = &done.summary;
    print!(
        "{}\n{}\n{}",
        family::markdown(s),
        family::esc_table(s),
        family::case_table(s)
    );
    println!(
        "{} scans in {:.0} s ({} skipped at the time bound, {} failed); wrote {}",
        done.rows.len(),
        done.elapsed_s,
        done.skipped,
        done.failures.len(),
        a.out.display()
    );
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

async fn reproduce(a: ReproduceArgs) -> anyhow::Result<()> {
    use sqdm_client::reproduce::{markdown, render, run};
    if a.render_only {
        print!("{}", markdown(&render(&a.out, a.threshold)?));
        return Ok(());
    }
    let mut cfg = match (&a.config, a.reduced) {
        (Some(p), _) => sqdm_client::error::read_json(p)?,
        (None, true) => ReproduceConfig::reduced(),
        (None, false) => ReproduceConfig::full(),
    };
    cfg.jobs = a.jobs.unwrap_or(cfg.jobs);
    cfg.learner_jobs = a.learner_jobs.unwrap_or(cfg.learner_jobs);
    cfg.nmse_threshold = a.threshold.unwrap_or(cfg.nmse_threshold);
    if !a.only.is_empty() {
        cfg.plans.retain(|p| a.only.contains(&p.surface));
    }
    let s = run(&cfg, &a.out, a.raw.as_deref(), a.merge).await?;
    print!("{}", markdown(&s));
    println!(
        "wrote {}/figures and {}/results in {:.0} s",
        a.out.display(),
        a.out.display(),
        s.elapsed_s
    );
    Ok(())
}

async fn scan(a: ScanArgs) -> anyhow::Result<()> {
    let mut o = a.common.settings()?;
    if a.live && a.ff.method().is_none() {
        anyhow::bail!(
            "--live shows the learner's page, and --ff {} uses no learner",
            a.ff
        );
    }
    o.learner.access.keep_open = a.live || a.keep_session;
    let surface = Arc::new(o.surface(a.surface)?);
    let (client, guard) = learner(&a.common.server, a.ff.method().is_some()).await?;
    let announce = match (&guard, a.live) {
        (Some(g), true) => Some(tokio::spawn(announce_live_page(
            g.service().clone(),
            g.http_addr,
        ))),
        _ => None,
    };
    let job = Job {
        dip: a.dip,
        source: a.ff,
        plant: o.plant,
        esc: a.esc.map_or(o.esc.clone(), |m| m.apply(&o.esc)),
        scan: ScanConfig {
            scan_time_s: a.scan_time,
            ..o.scan
        },
        learner: o.learner,
    };
    let bar = bar(
        surface.grid.height,
        "{msg} [{bar:40}] {pos}/{len} lines {elapsed_precise}",
    );
    bar.set_message(format!("{} {} {}", surface.name, a.dip.tag(), a.ff));
    let b = bar.clone();
    let (report, outcome) = run_job(surface.clone(), job, client, move |d, _| {
        b.set_position(d as u64)
    })
    .await?;
    bar.finish();
    write_outputs(&a.out, &surface, &report, &outcome)?;
    let path = a.out.join("surface.json");
    surface
        .save_json(&path)
        .with_context(|| format!("writing {}", path.display()))?;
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
    if let Some(t) = announce {
        t.abort();
    }
    if let Some(g) = guard {
        if a.live {
            let page = g.service().infos().last().map_or_else(
                || format!("http://{}/v1/live", g.http_addr),
                |i| format!("http://{}/v1/sessions/{}/live", g.http_addr, i.session_id),
            );
            println!("live view: {page} (served until Ctrl-C)");
            g.wait().await;
        } else {
            g.shutdown().await;
        }
    }
    Ok(())
}

async fn sweep(a: SweepArgs) -> anyhow::Result<()> {
    let cfg = SweepConfig {
        methods: a.methods,
        surfaces: a.surfaces,
        dips: a.dips,
        times_s: a.times,
        jobs: jobs_or_cores(a.jobs),
        settings: a.common.settings()?,
    };
    let (client, guard) = learner(&a.common.server, cfg.needs_learner()).await?;
    let bar = bar(
        cfg.len(),
        "sweep [{bar:40}] {pos}/{len} scans {elapsed_precise} {msg}",
    );
    let b = bar.clone();
    let done = sqdm_client::sweep::run(&cfg, client, &a.out, move || b.inc(1)).await?;
    bar.finish();
    for e in &done.failures {
        eprintln!("a scan failed: {e}");
    }
    print!("{}", sqdm_client::sweep::table::lines(&done.reports));
    println!("wrote {}", a.out.display());
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

async fn load(a: LoadArgs) -> anyhow::Result<()> {
    if let Some(url) = &a.server {
        check_loopback(url, a.allow_remote)?;
    }
    let (pixels, line_period_s) = a
        .preset
        .map_or((a.pixels, a.line_period), |p| p.size_and_period());
    let mut cfg = LoadConfig {
        microscopes: a.microscopes,
        duration_s: a.duration,
        line_period_s,
        pixels,
        method: a.method,
        seed: a.seed,
        budget_s: a.budget,
        max_evaluations: a.max_evaluations,
        metrics_addr: a.metrics_addr,
        warmup_lines: a
            .warmup_lines
            .unwrap_or(if a.preset.is_some() { 5 } else { 0 }),
        pixel_microscopes: a.pixel_microscopes,
        pixel_chunk: a.pixel_chunk,
        disconnect_at_s: a.disconnect_at,
        disconnect_for_s: a.disconnect_for,
        events_path: a.events.clone(),
        ..Default::default()
    };
    cfg.check()?;
    let (client, guard) = learner(&a.server, true).await?;
    let client = client.context("no learner")?;
    if let Some(g) = &guard {
        cfg.metrics_addr = cfg.metrics_addr.or(Some(g.http_addr));
    }
    let r = sqdm_client::load::run(client, cfg).await?;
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
    println!(
        "refined: {}/{} on time ({:.1} %), {} late, {} missing (server: {} skipped, {} withheld late), {} shared, {} cut but > 5 % early; slack p50/min/max {:.1}/{:.1}/{:.1} ms; evaluations per fit mean/p50 {:.1}/{:.0}; server CPU {:.1} ms/line",
        r.refined_on_time,
        r.predicted_lines,
        100.0 * r.on_time_fraction,
        r.refined_late,
        r.refined_missing,
        r.reported_skipped,
        r.reported_late,
        r.shared_fits,
        r.cut_early,
        r.slack_ms[0],
        r.slack_ms[1],
        r.slack_ms[2],
        r.evaluations_per_fit[0],
        r.evaluations_per_fit[1],
        r.server_cpu_ms_per_line
    );
    if r.pixel_chunks > 0 || r.resumes > 0 {
        println!(
            "pixels: {}/{} chunks answered in time, p50/p99/max {:.1}/{:.1}/{:.1} ms; {} resumes, lost on the server: {} acknowledged lines, {} acknowledged pixels; lines missing at image end {}",
            r.pixel_answered,
            r.pixel_chunks,
            r.pixel_ms[0],
            r.pixel_ms[1],
            r.pixel_ms[2],
            r.resumes,
            r.lines_lost,
            r.pixels_lost,
            r.lines_missing_at_close
        );
    }
    for e in &r.error_samples {
        println!("  error: {e}");
    }
    if let Some([p50, p99]) = r.server_provisional_ms {
        println!("server-side provisional p50/p99 <= {p50}/{p99} ms (histogram buckets)");
    }
    for c in &r.cut_early_samples {
        println!("  cut early: {c}");
    }
    if let Some(p) = &a.out {
        write_json(p, &r)?;
    }
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Cmd {
        Cli::try_parse_from(std::iter::once("sqdm-client").chain(args.iter().copied()))
            .unwrap_or_else(|e| panic!("{args:?}: {e}"))
            .cmd
    }

    #[test]
    fn the_spellings_readme_and_the_scripts_use_still_parse() {
        let Cmd::Scan(a) = parse(&["scan", "--ff", "fitc", "--surface", "r1", "--dip", "plus"])
        else {
            panic!("not a scan")
        };
        assert_eq!(
            (a.ff, a.surface, a.dip),
            (Source::FITC, SurfaceKind::R1, Dip::Plus)
        );
        for (spelling, dip) in [
            ("minus", Dip::Minus),
            ("v-", Dip::Minus),
            ("V-", Dip::Minus),
            ("vminus", Dip::Minus),
            ("v+", Dip::Plus),
            ("V+", Dip::Plus),
            ("vplus", Dip::Plus),
        ] {
            let Cmd::Scan(a) = parse(&["scan", "--dip", spelling, "--ff", "sod-sw"]) else {
                panic!("not a scan")
            };
            assert_eq!((a.dip, a.ff), (dip, Source::SOD_SW), "{spelling}");
        }
        let Cmd::Sweep(a) = parse(&[
            "sweep",
            "--methods",
            "none,previous,linear,fitc,sod-evolving",
            "--surfaces",
            "r1,r2,random",
            "--kernel",
            "iso",
        ]) else {
            panic!("not a sweep")
        };
        assert_eq!(a.methods.len(), 5);
        assert_eq!(
            a.surfaces,
            [SurfaceKind::R1, SurfaceKind::R2, SurfaceKind::Random]
        );
        assert_eq!(a.dips, [Dip::Plus, Dip::Minus]);
        assert_eq!(a.common.kernel, Some(KernelForm::Isotropic));
        let Cmd::Reproduce(a) = parse(&["reproduce", "--only", "r2", "--merge"]) else {
            panic!("not reproduce")
        };
        assert_eq!(a.only, [SurfaceKind::R2]);
        let Cmd::Load(a) = parse(&["load", "--method", "ssgpr"]) else {
            panic!("not load")
        };
        assert_eq!(a.method, Source::SSGPR);
        let Cmd::Family(a) = parse(&[
            "family",
            "--seeds",
            "201-203",
            "--sources",
            "previous,robust,oracle",
            "--dips",
            "v+",
        ]) else {
            panic!("not family")
        };
        assert_eq!(a.seeds.0, [201, 202, 203]);
        assert_eq!(
            a.sources,
            [Source::PREVIOUS, Source::ROBUST, Source::ORACLE]
        );
        assert_eq!(a.dips, [Dip::Plus]);
        assert_eq!(a.surfaces, [SurfaceKind::Random]);
    }

    #[test]
    fn a_misspelt_choice_is_refused_with_the_choices() {
        for args in [
            &["scan", "--ff", "fitcc"][..],
            &["scan", "--dip", "up"],
            &["scan", "--surface", "r3"],
            &["sweep", "--kernel", "rbf"],
        ] {
            let e = Cli::try_parse_from(std::iter::once("sqdm-client").chain(args.iter().copied()))
                .err()
                .unwrap_or_else(|| panic!("{args:?} parsed"))
                .to_string();
            assert!(e.contains("possible values"), "{args:?}: {e}");
        }
    }
}

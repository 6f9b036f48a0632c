//! What each subcommand does with its arguments: the library calls, the progress bars and what
//! is printed.

use std::sync::Arc;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use sqdm_client::error::write_json;
use sqdm_client::family::{self, FamilyArgs};
use sqdm_client::learner::LearnerClient;
use sqdm_client::load::{LoadConfig, check_loopback};
use sqdm_client::reproduce::ReproduceConfig;
use sqdm_client::run::{Job, jobs_or_cores, local_learner, run_job, write_outputs};
use sqdm_client::scan::ScanConfig;
use sqdm_client::sweep::SweepConfig;
use sqdm_learner::server::RunningServer;

use super::args::{LoadArgs, ReproduceArgs, ScanArgs, SweepArgs};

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

pub(crate) async fn family(a: FamilyArgs) -> anyhow::Result<()> {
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
    if !a.primed.is_empty() {
        print!(
            "{}",
            family::primed::primed_markdown(&done.rows, &a.primed, a.threshold)
        );
    }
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

pub(crate) async fn reproduce(a: ReproduceArgs) -> anyhow::Result<()> {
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

/// Prints how a scan ended.
fn print_result(report: &sqdm_client::report::Report) {
    if report.rescans > 0 || report.scan.adaptive {
        println!(
            "{} lines rescanned at a longer dwell; total time {:.1} s (fixed: {:.1} s)",
            report.rescans, report.elapsed_s, report.scan.scan_time_s
        );
    }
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
}

/// `scan --dips both`: the first dip, then the second primed by the first's session.
async fn scan_pair(a: ScanArgs, order: sqdm_client::primed::PairOrder) -> anyhow::Result<()> {
    let o = a.common.settings()?;
    if a.ff.method().is_none() {
        anyhow::bail!(
            "--dips primes the second dip's learner session, and --ff {} uses no learner",
            a.ff
        );
    }
    let surface = Arc::new(o.surface(a.surface)?);
    let (client, guard) = learner(&a.common.server, true).await?;
    let client = client.context("no learner")?;
    let job = |dip| Job {
        dip,
        source: a.ff,
        plant: o.plant.clone(),
        esc: a.esc.map_or(o.esc.clone(), |m| m.apply(&o.esc)),
        scan: ScanConfig {
            scan_time_s: a.scan_time,
            ..o.scan.clone()
        },
        learner: o.learner.clone(),
    };
    let (first, second) = order.dips();
    eprintln!(
        "{} {} then {} primed by it, {}",
        surface.name,
        first.label(),
        second.label(),
        a.ff
    );
    let (x, y) =
        sqdm_client::primed::run_primed_pair(surface.clone(), job(first), job(second), client)
            .await?;
    for ((report, outcome), dip, what) in [(x, first, "alone"), (y, second, "primed")] {
        let dir = a.out.join(dip.tag());
        write_outputs(&dir, &surface, &report, &outcome)?;
        print!("{} ({what}): ", dip.label());
        print_result(&report);
    }
    let path = a.out.join("surface.json");
    surface
        .save_json(&path)
        .with_context(|| format!("writing {}", path.display()))?;
    println!("wrote {}", a.out.display());
    if let Some(g) = guard {
        g.shutdown().await;
    }
    Ok(())
}

pub(crate) async fn scan(a: ScanArgs) -> anyhow::Result<()> {
    if let Some(order) = a.dips {
        return scan_pair(a, order).await;
    }
    let mut o = a.common.settings()?;
    a.speed.apply(&mut o.scan, &mut o.learner);
    if o.scan.adaptive && a.ff.method().is_none() {
        anyhow::bail!(
            "--adaptive follows the learner's dwell, and --ff {} uses no learner",
            a.ff
        );
    }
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
    print_result(&report);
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

pub(crate) async fn sweep(a: SweepArgs) -> anyhow::Result<()> {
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

pub(crate) async fn load(a: LoadArgs) -> anyhow::Result<()> {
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
        image_lines: a.image_lines,
        stagger: a.stagger,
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

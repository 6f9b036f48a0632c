//! Running the ladder: building the surfaces, scanning every case, source and scan time
//! (stopping a source's ladder once it is settled), and re-summarising an earlier run's CSV.

use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::config::{FamilyArgs, sources, stands_in};
use super::floors::{OneScan, Scanned, Search};
use super::output::write_all;
use super::primed;
use super::rows::{FamilyRow, rows_from_csv};
use super::summary::{Summary, summarise};
use crate::error::RunError;
use crate::esc::EscMismatch;
use crate::learner::LearnerClient;
use crate::run::Settings;
use crate::source::Source;
use crate::surface::{Surface, SurfaceConfig, SurfaceKind};
use sqdm_learner_client::proto;

/// What [`run`] produced (and wrote to `--out`).
#[derive(Debug)]
pub struct FamilyOutcome {
    /// Every scan that ran, sorted by surface, dip, source and scan time.
    pub rows: Vec<FamilyRow>,
    /// Their summary.
    pub summary: Summary,
    /// Scans not started at the time bound.
    pub skipped: usize,
    /// Scans that failed (an error, not an abort), with the error.
    pub failures: Vec<String>,
    /// Wall-clock seconds.
    pub elapsed_s: f64,
}

/// Re-summarises the CSV of an earlier run into `a.out`.
pub fn resummarise(a: &FamilyArgs, csv: &Path) -> Result<Summary, RunError> {
    let text = std::fs::read_to_string(csv).map_err(|source| RunError::Read {
        path: csv.to_path_buf(),
        source,
    })?;
    let rows =
        rows_from_csv(&text).map_err(|e| RunError::Config(format!("{}: {e}", csv.display())))?;
    let s = summarise(&rows, &a.baseline.to_string(), a.threshold);
    write_all(
        &a.out,
        &rows,
        &s,
        serde_json::json!({"summarised_from": csv}),
    )?;
    write_primed(a, &rows)?;
    Ok(s)
}

/// The surfaces of `a`: one random surface per seed, one R1/R2 with the first seed.
fn surfaces(a: &FamilyArgs, o: &Settings) -> Result<Vec<(u64, Arc<Surface>)>, RunError> {
    let mut out = Vec::new();
    for &kind in &a.surfaces {
        match kind {
            SurfaceKind::Random => {
                for &seed in &a.seeds.0 {
                    let cfg = SurfaceConfig {
                        kind,
                        pixels_x: Some(a.pixels),
                        pixels_y: Some(a.pixels),
                        seed,
                        ..o.surface.clone()
                    };
                    out.push((seed, Arc::new(Surface::build(&cfg, &o.plant)?)));
                }
            }
            SurfaceKind::R1 | SurfaceKind::R2 => {
                out.push((a.seeds.0[0], Arc::new(o.surface(kind)?)));
            }
        }
    }
    Ok(out)
}

/// Runs the benchmark and writes `a.out`; `learner` serves the learner sources (the caller
/// connects it when [`needs_learner`] says so); `on_done` is called after each scan.
pub async fn run(
    a: &FamilyArgs,
    learner: Option<LearnerClient>,
    on_done: impl Fn() + Clone + Send + 'static,
) -> Result<FamilyOutcome, RunError> {
    if a.times
        .iter()
        .flatten()
        .any(|t| !(*t > 0.0 && t.is_finite()))
    {
        return Err(RunError::Config("--times must be > 0".into()));
    }
    if !(a.bounds.len() == 2 && a.bounds[0] > 0.0 && a.bounds[1] > a.bounds[0]) {
        return Err(RunError::Config(
            "--bounds must be two times LO,HI with 0 < LO < HI".into(),
        ));
    }
    if !(a.tolerance > 0.0 && a.tolerance < 1.0) {
        return Err(RunError::Config("--tolerance must be in (0, 1)".into()));
    }
    if !(a.threshold > 0.0) {
        return Err(RunError::Config("--threshold must be > 0".into()));
    }
    if !(a.envelope_margin_v >= 0.0 && a.envelope_margin_v.is_finite()) {
        return Err(RunError::Config("--envelope-margin-v must be >= 0".into()));
    }
    if a.esc.is_empty() {
        return Err(RunError::Config("--esc names no ESC".into()));
    }
    for (k, m) in a.esc.iter().enumerate() {
        if a.esc[..k].contains(m) {
            return Err(RunError::Config(format!("--esc lists {m} twice")));
        }
    }
    let mut o = match &a.config {
        Some(p) => Settings::read(p)?,
        None => Settings::default(),
    };
    if a.rescans > 0 {
        o.scan.max_rescans = a.rescans;
    }
    o.scan.adaptive |= a.adaptive;
    if let Some(m) = a.dwell_margin_mv {
        o.learner.dwell_margin_v = m * 1e-3;
    }
    let surfaces = surfaces(a, &o)?;
    let sources = sources(a);
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(a.max_minutes.max(0.0) * 60.0);
    let sem = Arc::new(tokio::sync::Semaphore::new(a.jobs.max(1)));
    let mut tasks: Tasks = Vec::new();
    // Scans a source that tells the learner nothing would repeat under another stated time
    // constant: (surface, dip, source, the mismatch scanned, the one it stands for).
    let mut copies = Vec::new();
    for (seed, s) in &surfaces {
        for &dip in &a.dips {
            for (k, mismatch) in a.esc.iter().enumerate() {
                for &src in &sources {
                    if let Some(j) = stands_in(&a.esc, k, src) {
                        copies.push((s.name.clone(), dip, src, a.esc[j], *mismatch));
                        continue;
                    }
                    let one = OneScan {
                        surface: s.clone(),
                        seed: *seed,
                        dip,
                        source: src,
                        mismatch: *mismatch,
                        settings: o.clone(),
                        learner: learner.clone().filter(|_| src.method().is_some()),
                        per_line: a.per_line.then(|| a.out.join("scans")),
                        margin_v: a.envelope_margin_v,
                        deadline,
                        keep_map: src.method().is_some()
                            && a.primed.iter().any(|o| o.dips().0 == dip),
                        tag: None,
                    };
                    schedule(one, a, &sem, &on_done, &mut tasks).await?;
                }
            }
        }
    }
    let (mut rows, mut skipped, mut failures) = (Vec::new(), 0usize, Vec::new());
    let mut maps = Maps::new();
    for t in tasks {
        match t.await? {
            Ok(rs) => {
                for r in rs {
                    match r {
                        Some((r, map)) => {
                            if let Some(m) = map {
                                maps.insert(map_key(&r), m);
                            }
                            rows.push(r);
                        }
                        None => skipped += 1,
                    }
                }
            }
            Err(e) => failures.push(e.to_string()),
        }
    }
    let primed = Primed {
        a,
        o: &o,
        surfaces: &surfaces,
        sources: &sources,
        maps: &maps,
        deadline,
    };
    let (more, more_skipped, more_failures) = primed.run(&rows, learner, on_done).await?;
    rows.extend(more);
    skipped += more_skipped;
    failures.extend(more_failures);
    for (surface, dip, src, from, to) in copies {
        let (from, to, src) = (from.to_string(), to.to_string(), src.to_string());
        let same: Vec<FamilyRow> = rows
            .iter()
            .filter(|r| {
                r.surface == surface && r.dip == dip.tag() && r.source == src && r.esc == from
            })
            .map(|r| FamilyRow {
                esc: to.clone(),
                ..r.clone()
            })
            .collect();
        rows.extend(same);
    }
    let esc_rank = |r: &FamilyRow| {
        a.esc
            .iter()
            .position(|m| m.to_string() == r.esc)
            .unwrap_or(usize::MAX)
    };
    rows.sort_by(|x, y| {
        (&x.surface, &x.dip, esc_rank(x), &x.source)
            .cmp(&(&y.surface, &y.dip, esc_rank(y), &y.source))
            .then(x.scan_time_s.total_cmp(&y.scan_time_s))
    });
    let summary = summarise(&rows, &a.baseline.to_string(), a.threshold);
    let seeds: BTreeSet<u64> = surfaces.iter().map(|(k, _)| *k).collect();
    let elapsed_s = started.elapsed().as_secs_f64();
    let meta = serde_json::json!({
        "seeds": seeds, "pixels": a.pixels, "surfaces": a.surfaces, "dips": a.dips,
        "sources": sources.iter().map(Source::to_string).collect::<Vec<_>>(),
        "times_s": a.times, "bounds_s": a.times.is_none().then_some(&a.bounds),
        "tolerance": a.times.is_none().then_some(a.tolerance), "jobs": a.jobs, "elapsed_s": elapsed_s,
        "esc": a.esc.iter().map(EscMismatch::to_string).collect::<Vec<_>>(),
        "envelope_margin_v": a.envelope_margin_v,
        "primed": a.primed.iter().map(|o| o.name()).collect::<Vec<_>>(),
        "wrong_prior": a.wrong_prior,
        "skipped_scans": skipped, "failed_scans": failures.len(),
        "learner": o.learner,
    });
    write_all(&a.out, &rows, &summary, meta)?;
    write_primed(a, &rows)?;
    Ok(FamilyOutcome {
        rows,
        summary,
        skipped,
        failures,
        elapsed_s,
    })
}

/// `primed.md` under `--out`, with `--primed`.
type Tasks = Vec<tokio::task::JoinHandle<Result<Vec<Option<Scanned>>, RunError>>>;

/// Queues `one` at every rung of `--times`, or as one bisection search when there is none.
/// A ladder's permits are taken here, in order, so the time bound skips the last cases whole
/// rather than random scans of every case. The semaphore is never closed.
async fn schedule(
    one: OneScan,
    a: &FamilyArgs,
    sem: &Arc<tokio::sync::Semaphore>,
    on_done: &(impl Fn() + Clone + Send + 'static),
    tasks: &mut Tasks,
) -> Result<(), RunError> {
    match &a.times {
        Some(times) => {
            for &t in times {
                let permit = sem
                    .clone()
                    .acquire_owned()
                    .await
                    .map_err(|e| RunError::Config(format!("scan queue: {e}")))?;
                let (one, done) = (one.clone(), on_done.clone());
                tasks.push(tokio::spawn(async move {
                    let _permit = permit;
                    let r = one.run(t).await;
                    done();
                    Ok(vec![r?])
                }));
            }
        }
        None => {
            let (sem, done) = (sem.clone(), on_done.clone());
            let search = Search {
                bounds: (a.bounds[0], a.bounds[1]),
                tolerance: a.tolerance,
                threshold: a.threshold,
            };
            tasks.push(tokio::spawn(
                async move { search.run(&one, &sem, done).await },
            ));
        }
    }
    Ok(())
}

fn write_primed(a: &FamilyArgs, rows: &[FamilyRow]) -> Result<(), RunError> {
    if a.primed.is_empty() {
        return Ok(());
    }
    let path = a.out.join("primed.md");
    std::fs::write(&path, primed::primed_markdown(rows, &a.primed, a.threshold))
        .map_err(RunError::io(&path))
}

/// The first dips' measured maps by (surface, dip, source, esc, scan time's bits).
type Maps = std::collections::HashMap<(String, String, String, String, u64), proto::PriorMap>;

fn map_key(r: &FamilyRow) -> (String, String, String, String, u64) {
    (
        r.surface.clone(),
        r.dip.clone(),
        r.source.clone(),
        r.esc.clone(),
        r.scan_time_s.to_bits(),
    )
}

/// The second pass of `--primed`: the second dip of each image primed by the first dip's map
/// (at its shortest good time), and with `--wrong-prior` by the next seed's.
struct Primed<'a> {
    a: &'a FamilyArgs,
    o: &'a Settings,
    surfaces: &'a [(u64, Arc<Surface>)],
    sources: &'a [Source],
    maps: &'a Maps,
    deadline: Instant,
}

impl Primed<'_> {
    /// The prior of (surface `k`, first dip, source, esc): the first dip's map at its prior rung.
    fn prior(
        &self,
        rows: &[FamilyRow],
        k: usize,
        first: &str,
        src: &str,
        esc: &str,
    ) -> Option<proto::PriorMap> {
        let name = &self.surfaces[k].1.name;
        let t = primed::prior_rung(rows, (name, first, src, esc), self.a.threshold)?;
        self.maps
            .get(&(
                name.clone(),
                first.to_string(),
                src.to_string(),
                esc.to_string(),
                t.to_bits(),
            ))
            .cloned()
    }

    async fn run(
        &self,
        rows: &[FamilyRow],
        learner: Option<LearnerClient>,
        on_done: impl Fn() + Clone + Send + 'static,
    ) -> Result<(Vec<FamilyRow>, usize, Vec<String>), RunError> {
        let a = self.a;
        let (mut out, mut skipped, mut failures) = (Vec::new(), 0usize, Vec::new());
        if a.primed.is_empty() {
            return Ok((out, skipped, failures));
        }
        let Some(client) = learner else {
            return Err(RunError::Config("--primed needs a learner source".into()));
        };
        let sem = Arc::new(tokio::sync::Semaphore::new(a.jobs.max(1)));
        let mut tasks: Tasks = Vec::new();
        // Only random surfaces share a grid across seeds: they are the wrong priors' cases.
        let random: Vec<usize> = (0..self.surfaces.len())
            .filter(|&k| self.surfaces[k].1.name.starts_with("random-"))
            .collect();
        for (k, (seed, s)) in self.surfaces.iter().enumerate() {
            let wrong_from = random
                .iter()
                .position(|&j| j == k)
                .filter(|_| a.wrong_prior && random.len() > 1)
                .map(|p| random[(p + 1) % random.len()]);
            for &order in &a.primed {
                let (first, second) = order.dips();
                for mismatch in &a.esc {
                    for src in self.sources.iter().filter(|s| s.method().is_some()) {
                        // As the first dips' rows name the source (adaptive scans apart).
                        let sname = if self.o.scan.adaptive {
                            format!("{src}+adaptive")
                        } else {
                            src.to_string()
                        };
                        let esc = mismatch.to_string();
                        let priors = [
                            (false, self.prior(rows, k, first.tag(), &sname, &esc)),
                            (
                                true,
                                wrong_from
                                    .and_then(|j| self.prior(rows, j, first.tag(), &sname, &esc)),
                            ),
                        ];
                        for (wrong, prior) in priors {
                            let Some(prior) = prior else { continue };
                            let mut settings = self.o.clone();
                            settings.learner.access.prior_map = Some(prior);
                            let one = OneScan {
                                surface: s.clone(),
                                seed: *seed,
                                dip: second,
                                source: *src,
                                mismatch: *mismatch,
                                settings,
                                learner: Some(client.clone()),
                                per_line: None,
                                margin_v: a.envelope_margin_v,
                                deadline: self.deadline,
                                keep_map: false,
                                tag: Some(primed::primed_tag(second, wrong)),
                            };
                            schedule(one, a, &sem, &on_done, &mut tasks).await?;
                        }
                    }
                }
            }
        }
        for t in tasks {
            match t.await? {
                Ok(rs) => {
                    for r in rs {
                        match r {
                            Some((r, _)) => out.push(r),
                            None => skipped += 1,
                        }
                    }
                }
                Err(e) => failures.push(e.to_string()),
            }
        }
        Ok((out, skipped, failures))
    }
}

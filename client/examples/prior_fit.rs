//! How much of one dip the other explains, on the simulation's surfaces: the numbers behind
//! `docs/design/primed-dips.md`.
//!
//! Per surface and direction (V+ from V-, V- from V+), on the reference maps:
//! - `prev`: RMS one-line-ahead error of the previous line, `V(., y) - V(., y-1)`, mV;
//! - `affine`: RMS residual of the best global affine map `a P + b` of the other dip, mV, and
//!   the share of the map's variance it leaves;
//! - `carry`: RMS one-line-ahead error of the candidate the server uses,
//!   `V(., y-1) + a (P(., y) - P(., y-1))` with that `a`: the residual's own line-to-line change;
//! - `carry1`: the same with `a = 1` (the physics' value where alpha is constant).
//!
//! `cargo run --release -p sqdm-client --example prior_fit -- 1-20`

use sqdm_client::plant::PlantConfig;
use sqdm_client::surface::{Surface, SurfaceConfig, SurfaceKind};

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    (s / n.max(1) as f64).sqrt()
}

/// (prev, affine residual, residual share of variance, carry, carry1, a), V.
fn fit(v: &[f64], p: &[f64], w: usize, h: usize) -> [f64; 6] {
    let n = v.len() as f64;
    let (mv, mp) = (v.iter().sum::<f64>() / n, p.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in v.iter().zip(p) {
        sxy += (a - mv) * (b - mp);
        sxx += (b - mp) * (b - mp);
        syy += (a - mv) * (a - mv);
    }
    let a = sxy / sxx;
    let resid = rms(v.iter().zip(p).map(|(y, x)| y - mv - a * (x - mp)));
    let share = resid * resid / (syy / n);
    let step = |k: usize, s: f64| v[k] - v[k - w] - s * (p[k] - p[k - w]);
    let prev = rms((w..w * h).map(|k| step(k, 0.0)));
    let carry = rms((w..w * h).map(|k| step(k, a)));
    let carry1 = rms((w..w * h).map(|k| step(k, 1.0)));
    [prev, resid, share, carry, carry1, a]
}

fn main() {
    let arg = std::env::args().nth(1).unwrap_or_else(|| "1-20".into());
    let seeds = sqdm_client::family::parse_seeds(&arg).expect("seeds like 1-20");
    let plant = PlantConfig::default();
    let mut surfaces = Vec::new();
    for &seed in &seeds.0 {
        let cfg = SurfaceConfig {
            kind: SurfaceKind::Random,
            pixels_x: Some(48),
            pixels_y: Some(48),
            seed,
            ..Default::default()
        };
        surfaces.push(Surface::build(&cfg, &plant).expect("surface"));
    }
    for kind in [SurfaceKind::R1, SurfaceKind::R2] {
        let cfg = SurfaceConfig {
            kind,
            ..Default::default()
        };
        surfaces.push(Surface::build(&cfg, &plant).expect("surface"));
    }
    println!(
        "| surface | direction | prev mV | affine residual mV (share of variance) | carry mV | carry a=1 mV | a |"
    );
    println!("|---|---|---|---|---|---|---|");
    let mut ratios = Vec::new();
    for s in &surfaces {
        let (w, h) = (s.grid.width, s.grid.height);
        for (name, v, p) in [
            ("V+ from V-", &s.reference_plus, &s.reference_minus),
            ("V- from V+", &s.reference_minus, &s.reference_plus),
        ] {
            let [prev, resid, share, carry, carry1, a] = fit(v, p, w, h);
            if s.name.starts_with("random") {
                ratios.push(prev / carry);
            }
            println!(
                "| {} | {name} | {:.2} | {:.2} ({:.1e}) | {:.3} | {:.3} | {:.3} |",
                s.name,
                1e3 * prev,
                1e3 * resid,
                share,
                1e3 * carry,
                1e3 * carry1,
                a
            );
        }
    }
    let geo = (ratios.iter().map(|r| r.ln()).sum::<f64>() / ratios.len() as f64).exp();
    println!(
        "\nrandom surfaces: previous-line error / carried-residual error, geometric mean {geo:.1} over {} maps",
        ratios.len()
    );
}

#!/usr/bin/env python3
"""Every row of the performance table, each beside its anchor, in one run.

Rows (release builds; the GP rows from the crate's own benches, the last from the load client):
  1. FITC NLML + gradient at R2 (n = 1000, m = 333): ours with Par::Seq and Par::rayon(2)
     (alternating samples in one bench run), against GPy on the same data (1 BLAS thread and
     the default thread count), measured right after in the same script run.
  2. The FITC pixel path at R2 (pixel in + oldest out + next pixel predicted) p50 / p99, against
     the fresh conditioning of the same window in the same bench run and the 100 / 250 us target.
  3. SSGPR and the sliding-window SoD on the same path, against 2x FITC's p50 of the same run.
  4. Provisional latency at the client with 8 R2 microscopes (`sqdm-client load --preset r2
     --microscopes 8`), against the server's own figure from the same run and the 10 ms target.

Wall-clock figures on a shared machine move with its load: the script prints the load average
before each row, and the comparisons that matter are the ratios within one run.

Run from the repository root or anywhere:
  python3 gp/scripts/perf_table.py [--pixel-runs 2] [--load-seconds 600] [--no-load] [--no-gpy]
GPy: python3 -m venv /tmp/gpyenv && /tmp/gpyenv/bin/pip install GPy, then run this script with
/tmp/gpyenv/bin/python (without GPy the GPy column says so). The load row needs
`cargo build --release -p sqdm-learner -p sqdm-client` (the script builds it if missing).
"""

import argparse
import json
import os
import re
import subprocess
import sys

GP = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
ROOT = os.path.join(GP, "..")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def load_average():
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def cargo_bench(bench, env_var, value):
    env = dict(os.environ, **{env_var: value})
    out = subprocess.run(["cargo", "bench", "-p", "sqdm-gp", "--bench", bench], cwd=ROOT,
                         env=env, check=True, capture_output=True, text=True).stdout
    return out


def row(cells):
    print("| " + " | ".join(cells) + " |")


def fitc_eval_row(no_gpy):
    la = load_average()
    out = cargo_bench("gp_fitc", "GP_FITC_BENCH", "summary")
    seq = float(re.search(r"MEDIAN R2_fitc_nlml_grad_seq_ms=([0-9.]+)", out).group(1))
    par = float(re.search(r"MEDIAN R2_fitc_nlml_grad_rayon2_ms=([0-9.]+)", out).group(1))
    pair = re.search(r"R2 FITC NLML\+grad Par::Seq / Par::rayon\(2\) wall, median of \d+ "
                     r"alternating pairs: ([0-9.]+)x", out).group(1)
    gpy = "GPy not installed"
    if not no_gpy:
        try:
            from bench_vs_gpy import gpy_median
            g1 = gpy_median(200, 1)["median"] * 1e3
            gd = gpy_median(200, None)["median"] * 1e3
            gpy = (f"GPy {g1:.1f} ms (1 thread), {gd:.1f} ms (default threads): "
                   f"{g1 / par:.1f}x / {gd / par:.1f}x slower than ours with Par::rayon(2), "
                   f"{g1 / seq:.1f}x / {gd / seq:.1f}x than Par::Seq; target >= 10x")
        except (ImportError, subprocess.CalledProcessError) as e:
            gpy = f"GPy not run ({type(e).__name__})"
    row(["FITC NLML + gradient, R2, wall median",
         f"Par::Seq {seq:.2f} ms, Par::rayon(2) {par:.2f} ms (Seq/rayon2 per pair {pair}x)",
         gpy, f"load {la}"])


def pixel_rows(runs):
    pat = r"R2 {}: wall p50 ([0-9.]+) us p99 ([0-9.]+) us \| thread cpu p50 ([0-9.]+) us p99 ([0-9.]+) us"
    for k in range(runs):
        la = load_average()
        out = cargo_bench("gp_fitc_incremental", "GP_FITC_INC_BENCH", "summary")
        get = lambda name: [float(v) for v in re.search(pat.format(name), out).groups()]
        fitc = get("incremental_update_predict_next")
        fresh = get("fresh_condition_predict_next")
        row([f"FITC pixel path, R2, run {k + 1} (wall / thread CPU)",
             f"p50 {fitc[0]:.1f} / {fitc[2]:.1f} us, p99 {fitc[1]:.1f} / {fitc[3]:.1f} us",
             f"target p50 <= 100 us, p99 <= 250 us; fresh conditioning {fresh[0] / 1e3:.2f} ms "
             f"p50 ({fresh[0] / fitc[0]:.0f}x)", f"load {la}"])
        for label, name in (("SSGPR", "ssgpr"), ("SoD", "sod")):
            v = get(f"{name}_incremental_update_predict_next")
            row([f"{label} pixel path, R2, run {k + 1} (wall / thread CPU)",
                 f"p50 {v[0]:.1f} / {v[2]:.1f} us, p99 {v[1]:.1f} / {v[3]:.1f} us",
                 f"target <= 2x FITC's p50: {v[0] / fitc[0]:.2f}x wall, "
                 f"{v[2] / fitc[2]:.2f}x CPU", f"load {la}"])


def load_row(seconds):
    client = os.path.join(ROOT, "target", "release", "sqdm-client")
    if not os.path.exists(client):
        subprocess.run(["cargo", "build", "--release", "-p", "sqdm-learner", "-p",
                        "sqdm-client"], cwd=ROOT, check=True)
    la = load_average()
    out_json = os.path.join(ROOT, "target", "perf_table_load.json")
    subprocess.run([client, "load", "--preset", "r2", "--microscopes", "8", "--duration",
                    str(seconds), "--out", out_json], cwd=ROOT, check=True,
                   capture_output=True, text=True)
    with open(out_json) as f:
        r = json.load(f)
    p50, p99, mx = r["provisional_ms"]
    server = r.get("server_provisional_ms")
    srv = f"server p50 <= {server[0]:g} ms, p99 <= {server[1]:g} ms" if server else "server: n/a"
    row([f"provisional at the client, 8 R2 microscopes, {seconds} s",
         f"p50 {p50:.1f} ms, p99 {p99:.1f} ms, max {mx:.1f} ms",
         f"target p99 <= 10 ms; {srv} (its histogram's bucket bounds)",
         f"load {la}, on time {r['on_time_fraction']:.3f}"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixel-runs", type=int, default=2)
    ap.add_argument("--load-seconds", type=int, default=600)
    ap.add_argument("--no-load", action="store_true")
    ap.add_argument("--no-gpy", action="store_true")
    a = ap.parse_args()
    row(["measure", "ours", "anchor / target", "conditions"])
    row(["---"] * 4)
    fitc_eval_row(a.no_gpy)
    pixel_rows(a.pixel_runs)
    if not a.no_load:
        load_row(a.load_seconds)


if __name__ == "__main__":
    main()

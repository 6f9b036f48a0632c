#!/usr/bin/env python3
"""GPy's FITC NLML + gradient at R2 (n = 1000, m = 333) against ours, on identical data.

The data are the closed-form surface of benches/gp_fitc.rs (same formula, no RNG); the script
checks that GPy's NLML equals the one the Rust bench prints (same hyperparameters, Z, and
GPy's absolute 1e-6 jitter), so both time the same problem. GPy is timed with one BLAS thread
(like our Par::Seq) and with the default thread count. On a shared machine wall times include
other jobs' time slices, so both sides also report this thread's CPU time (Python's
time.thread_time, the bench's CLOCK_THREAD_CPUTIME_ID); with one BLAS thread GPy does all its
work on the calling thread, so the CPU comparison is like for like.

Run: python3 -m venv /tmp/gpyenv && /tmp/gpyenv/bin/pip install GPy
     cd gp && /tmp/gpyenv/bin/python scripts/bench_vs_gpy.py [--no-rust]   (paths are from gp/)
"""

import os
import re
import subprocess
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def gpy_median(width, threads, reps=15):
    """Median seconds of one GPy FITC NLML + full gradient (kernel, noise and Z) at width."""
    code = f"""
import os, time, json
import numpy as np
import GPy
W = {width}
L = 5
n = W * L
x = np.array([[float(i % W), float(i // W)] for i in range(n)])
def surface(px, py, width):
    bx = px - 0.6 * width; by = py - 3.0; w = 0.15 * width
    return (0.5 + 0.05 * np.sin(px / 17.0) * np.cos(py / 23.0)
            + 0.03 * np.exp(-(bx * bx + by * by) / (2.0 * w * w))
            + 0.002 * np.sin(1000.0 * (0.7 * px + 1.3 * py + 0.1)))
y = surface(x[:, 0], x[:, 1], float(W))
m = int(round(n / 3.0))
idx = [((2 * k + 1) * n) // (2 * m) for k in range(m)]
z = x[idx].copy()
ell, sf, sn, c = 8.0, 0.05, 0.005, 0.5
model = GPy.core.SparseGP(x, (y - c)[:, None], z, GPy.kern.RBF(2, variance=sf**2, lengthscale=ell),
    GPy.likelihoods.Gaussian(variance=sn**2),
    inference_method=GPy.inference.latent_function_inference.FITC())
p = model.optimizer_array.copy()
model._objective_grads(p)
ts, cs = [], []
for _ in range({reps}):
    t, c = time.perf_counter(), time.thread_time()
    f, g = model._objective_grads(p)
    ts.append(time.perf_counter() - t)
    cs.append(time.thread_time() - c)
ts.sort()
cs.sort()
print(json.dumps({{"median": ts[len(ts) // 2], "cpu": cs[len(cs) // 2],
                  "nlml": float(-model.log_likelihood()), "m": m}}))
"""
    env = dict(os.environ)
    if threads is not None:
        for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[k] = str(threads)
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True).stdout
    import json
    return json.loads(out.strip().splitlines()[-1])


def rust_summary():
    env = dict(os.environ, GP_FITC_BENCH="summary")
    out = subprocess.run(["cargo", "bench", "--bench", "gp_fitc"], cwd=ROOT, env=env,
                         check=True, capture_output=True, text=True).stdout
    return out


def main():
    res1 = gpy_median(200, 1)
    resd = gpy_median(200, None)
    print(f"GPy FITC NLML+grad R2 (n=1000, m={res1['m']}): median {res1['median']*1e3:.2f} ms wall, "
          f"{res1['cpu']*1e3:.2f} ms thread CPU (1 BLAS thread); {resd['median']*1e3:.2f} ms wall "
          f"(default threads); NLML {res1['nlml']:.12e}")
    if "--no-rust" in sys.argv:
        return
    out = rust_summary()
    print(out)
    ours = float(re.search(r"MEDIAN R2_fitc_nlml_grad_seq_ms=([0-9.]+)", out).group(1))
    ours_cpu = float(re.search(r"MEDIAN R2_fitc_nlml_grad_seq_cpu_ms=([0-9.]+)", out).group(1))
    nlml = float(re.search(r"R2 NLML \(absolute jitter 1e-6\) = ([-+0-9.e]+)", out).group(1))
    rel = abs(nlml - res1["nlml"]) / abs(res1["nlml"])
    print(f"same problem: Rust NLML {nlml:.12e} vs GPy {res1['nlml']:.12e} (rel diff {rel:.1e})")
    print(f"wall: Rust (faer, Par::Seq) {ours:.3f} ms vs GPy {res1['median']*1e3:.2f} ms "
          f"(1 thread): {res1['median']*1e3/ours:.1f}x; vs GPy default threads: "
          f"{resd['median']*1e3/ours:.1f}x")
    print(f"thread CPU: Rust {ours_cpu:.3f} ms vs GPy {res1['cpu']*1e3:.2f} ms (1 thread): "
          f"{res1['cpu']*1e3/ours_cpu:.1f}x")
    if rel > 1e-6:
        sys.exit("the two sides did not evaluate the same problem")


if __name__ == "__main__":
    main()

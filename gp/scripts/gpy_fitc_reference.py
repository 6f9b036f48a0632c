#!/usr/bin/env python3
"""Writes tests/fixtures/gpy_fitc.json: GPy's FITC NLML, gradient and latent predictions on a few
small seeded problems, for tests/gp_fitc.rs to compare against (CI does not install GPy).

GPy's conventions, matched on the Rust side: no mean function (y is centred with the model's
constant mean c here), an absolute jitter of 1e-6 added to Kmm (FITC.const_jitter), Gaussian
likelihood variance sn^2. -m.log_likelihood() is the NLML; m.predict_noiseless the latent mean
and variance. The gradient is GPy's, converted to the Rust layout
[log ell.., log sf, log sn, mean, Z (m x d row-major)].

Run: python3 -m venv /tmp/gpyenv && /tmp/gpyenv/bin/pip install GPy
     cd gp && /tmp/gpyenv/bin/python scripts/gpy_fitc_reference.py   (paths are from gp/)
"""

import json
import os

import numpy as np
import GPy

CASES = [
    # name, seed, n, m, ard, ell, sf, sn, c
    ("iso_small", 1, 40, 12, False, [1.3], 0.7, 0.1, 0.2),
    ("ard_medium", 2, 90, 25, True, [0.9, 1.7], 1.2, 0.05, -0.4),
    ("iso_raster", 3, 150, 50, False, [2.5], 0.3, 0.02, 1.1),
]


def problem(seed, n, m):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, 6.0, size=(n, 2))
    y = 0.3 + np.sin(0.9 * x[:, 0]) * np.cos(0.5 * x[:, 1]) + 0.05 * rng.standard_normal(n)
    z = rng.uniform(0.0, 6.0, size=(m, 2))
    xs = rng.uniform(-0.5, 6.5, size=(17, 2))
    return x, y, z, xs


def build(x, y, z, ard, ell, sf, sn, c):
    kern = GPy.kern.RBF(2, variance=sf**2, lengthscale=np.array(ell), ARD=ard)
    lik = GPy.likelihoods.Gaussian(variance=sn**2)
    return GPy.core.SparseGP(
        x,
        (y - c)[:, None],
        z.copy(),
        kern,
        lik,
        inference_method=GPy.inference.latent_function_inference.FITC(),
    )


def case(name, seed, n, m, ard, ell, sf, sn, c):
    x, y, z, xs = problem(seed, n, m)
    model = build(x, y, z, ard, ell, sf, sn, c)
    # GPy's analytic d/d(variance) treats the constant jitter as if it scaled with the variance
    # (it disagrees with GPy's own finite differences at ~1e-5 relative), so the log sf entry is
    # checked against finite differences of GPy's NLML instead: Richardson-extrapolated central
    # differences with a large step, because the ill-conditioned Kmm of the last case makes
    # GPy's NLML noisy at ~1e-9 and a small step would amplify that.
    def central(h):
        fp = -float(build(x, y, z, ard, ell, sf * np.exp(h), sn, c).log_likelihood())
        fm = -float(build(x, y, z, ard, ell, sf * np.exp(-h), sn, c).log_likelihood())
        return (fp - fm) / (2 * h)

    fd_log_sf = (4 * central(1e-3) - central(2e-3)) / 3
    nlml = -float(model.log_likelihood())
    mu, var = model.predict_noiseless(xs)
    # GPy's gradients are of the log likelihood w.r.t. the natural parameters.
    d_ell = -np.atleast_1d(model.kern.lengthscale.gradient) * np.array(ell)
    d_log_sf = -float(model.kern.variance.gradient[0]) * 2.0 * sf**2
    d_log_sn = -float(model.likelihood.variance.gradient[0]) * 2.0 * sn**2
    d_z = -np.asarray(model.Z.gradient)
    return {
        "name": name,
        "x": x.tolist(),
        "y": y.tolist(),
        "z": z.tolist(),
        "xs": xs.tolist(),
        "log_ell": np.log(ell).tolist(),
        "log_sf": float(np.log(sf)),
        "log_sn": float(np.log(sn)),
        "mean": c,
        "jitter": GPy.inference.latent_function_inference.FITC.const_jitter,
        "nlml": nlml,
        # The mean's gradient is not a GPy parameter: -sum(K~^-1 (y - c)) is checked by FD.
        "grad_no_mean": d_ell.tolist() + [d_log_sf, d_log_sn],
        "fd_log_sf": fd_log_sf,
        "grad_z": d_z.reshape(-1).tolist(),
        "pred_mean": (mu[:, 0] + c).tolist(),
        "pred_var": var[:, 0].tolist(),
    }


def main():
    out = {
        "generator": "scripts/gpy_fitc_reference.py",
        "gpy_version": GPy.__version__,
        "numpy_version": np.__version__,
        "cases": [case(*c) for c in CASES],
    }
    path = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "gpy_fitc.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    for c in out["cases"]:
        n_ell = len(c["log_ell"])
        print(c["name"], "nlml", c["nlml"], "dlogsf analytic", c["grad_no_mean"][n_ell],
              "fd", c["fd_log_sf"])


if __name__ == "__main__":
    main()

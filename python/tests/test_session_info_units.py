"""SessionInfo read as a client would, against the proto's documentation.

Each test runs a short scan, reads GetSession, rebuilds the model the documented way in numpy
(dense matrices, from the published formulas, no code shared with the server: FITC as in
Snelson & Ghahramani 2006 / GPML infFITC, SSGPR as in Lazaro-Gredilla et al. 2010) on the lines the client itself sent, and compares with the
server's Predict at points off the grid, and with its NLML. Agreement to ~1e-9 means the fields
mean what the proto says (units included); each test also shows that a plausible misreading
is far off, so the comparison can fail.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import sqdm_learner as sq

PIXELS, LINES = 16, 12
# Unequal pitches and an origin off zero, so x/y mix-ups and relative-vs-absolute positions show.
PITCH_X, PITCH_Y, ORIGIN = 2.5, 3.0, (10.0, -5.0)
SENT = 7  # lines 0..6; the default active set is the last 5 of them for FITC and SSGPR


def surface(seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid(ORIGIN[1] + np.arange(LINES) * PITCH_Y, ORIGIN[0] + np.arange(PIXELS) * PITCH_X,
                       indexing="ij")
    v = -0.6 + 0.04 * np.sin(2 * np.pi * x / 30.0) * np.cos(2 * np.pi * y / 40.0)
    return v + rng.normal(0.0, 1e-3, v.shape)


def scan(server, **cfg) -> tuple[sq.SessionInfo, sq.Prediction, np.ndarray, np.ndarray, np.ndarray,
                                 sq.LinePrediction, np.ndarray]:
    """Sends SENT lines (waiting for each refined prediction, so no fit is left running), then
    reads GetSession, Predict at random points and GetSession again. Returns (info, prediction,
    points, training X, training y, the last refined LinePrediction, its line's pixel positions)."""
    img = surface()
    with sq.Client(server.grpc_addr) as client:
        t0 = time.time()
        # The GP policy: the served mean is the GP's, which the numpy model rebuilds.
        s = client.create_session(sq.session_config(PIXELS, LINES, PITCH_X, PITCH_Y, origin=ORIGIN,
                                                    max_evaluations=30, seed=3, feedforward="gp",
                                                    **cfg))
        with s.scan() as stream:
            for j in range(SENT):
                stream.send_line(j, img[j], budget_seconds=5.0)
                last = stream.next_prediction(kind="refined", target_line=j + 1, timeout=30)
        info = s.info()
        rng = np.random.default_rng(0)
        pts = np.column_stack([rng.uniform(ORIGIN[0] - 5, ORIGIN[0] + 45, 40),
                               rng.uniform(ORIGIN[1] - 5, ORIGIN[1] + 30, 40)])
        pred = s.predict(pts)
        after = s.info()
        t1 = time.time()
        s.close()
    # One model throughout: nothing changed between the two reads.
    assert info.model_version == pred.model_version == after.model_version == last.model_version
    # Every line's refined prediction came, so each one counts as sent in time (budget 5 s).
    assert (info.refined_on_time, info.refined_late, info.refined_skipped) == (SENT, 0, 0), info
    # Timestamps are seconds since the Unix epoch.
    assert t0 - 1.0 <= info.created_at <= info.updated_at <= t1 + 1.0, (t0, info.created_at, info.updated_at, t1)
    # The active set: lines active_first_line..active_last_line, every pixel valid.
    assert info.lines_received == SENT and info.last_line_index == SENT - 1
    lines = range(info.active_first_line, info.active_last_line + 1)
    assert info.active_last_line == SENT - 1 and len(lines) == info.config.active_lines
    assert info.active_points == len(lines) * PIXELS == last.points_used
    g = info.grid
    assert (g.pitch_x, g.pitch_y, g.origin_x, g.origin_y) == (PITCH_X, PITCH_Y, *ORIGIN)
    X = np.vstack([g.line_positions(k) for k in lines])  # nm, from the documented grid formula
    y = np.concatenate([img[k] for k in lines])
    # The last refined prediction is the model's prediction of that line's pixels.
    line_pred = g.line_positions(last.target_line)
    assert last.mean.shape == (PIXELS,)
    return info, pred, pts, X, y, last, line_pred


def se(a: np.ndarray, b: np.ndarray, ell: np.ndarray, sf: float) -> np.ndarray:
    """k(a, b) = sf^2 exp(-1/2 sum_k (a_k - b_k)^2 / ell_k^2)."""
    d = (a[:, None, :] - b[None, :, :]) / ell
    return sf**2 * np.exp(-0.5 * np.sum(d * d, axis=-1))


def gaussian_nlml(K: np.ndarray, r: np.ndarray) -> float:
    """-log N(r; 0, K), dense."""
    sign, logdet = np.linalg.slogdet(K)
    assert sign > 0
    return 0.5 * (r @ np.linalg.solve(K, r) + logdet + len(r) * np.log(2 * np.pi))


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def ssgpr_dense(X, y, S, W, sf, sn, c, Xs):
    """A sparse-spectrum GP with frequencies W (m x 2, rad/nm), built as the dense GP with the
    covariance sf^2/m sum_r cos(w_r . (a - b)) + sn^2 [a = b] (Lazaro-Gredilla et al. 2010)."""
    m = W.shape[0]
    k = lambda A, B: sf**2 / m * np.cos((A @ W.T)[:, None, :] - (B @ W.T)[None, :, :]).sum(-1)
    K = k(X, X) + sn**2 * np.eye(len(X))
    Ks = k(Xs, X)
    r = y - c
    mean = c + Ks @ np.linalg.solve(K, r)
    var = sf**2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))  # k(x, x) = sf^2
    return mean, var, gaussian_nlml(K, r)


def test_ssgpr_inducing_inputs_are_length_scale_scaled_spectral_points(server):
    """SSGPR: SessionInfo.inducing_inputs are s_r (dimensionless), the frequencies are
    w_r = s_r / ell in rad/nm. Read as documented before (spectral points in 1/nm, either as
    angular frequencies or times 2 pi) the model is badly off."""
    info, pred, pts, X, y, last, line_pts = scan(server, method="ssgpr")
    h = info.last_fit.hyperparameters
    assert set(h) == {"ell", "sf", "sn", "mean"}, h  # isotropic by default
    ell, sf, sn, c = np.array([h["ell"]] * 2), h["sf"], h["sn"], h["mean"]
    S = info.inducing_inputs
    m = S.shape[0]
    assert m == round(info.config.inducing_ratio * info.active_points), (m, info.active_points)
    W = info.spectral_frequencies()
    assert np.allclose(W, S / ell, rtol=0, atol=0)
    mean, var, nlml = ssgpr_dense(X, y, S, W, sf, sn, c, pts)
    assert rel(pred.mean - c, mean - c) < 1e-9, rel(pred.mean - c, mean - c)
    assert rel(pred.variance, var) < 1e-7, rel(pred.variance, var)
    assert pred.noise_variance == pytest.approx(sn**2, rel=1e-12)
    assert info.last_fit.nlml == pytest.approx(nlml, rel=1e-9, abs=1e-8)
    mean_line, _, _ = ssgpr_dense(X, y, S, W, sf, sn, c, line_pts)
    assert rel(last.mean - c, mean_line - c) < 1e-9
    # The old documentation's reading: the points themselves as (angular or cyclic) 1/nm.
    for wrong in (S, 2 * np.pi * S):
        m_wrong, _, _ = ssgpr_dense(X, y, S, wrong, sf, sn, c, pts)
        assert rel(pred.mean - c, m_wrong - c) > 0.1


def fitc_dense(X, y, Z, ell, sf, sn, c, Xs, jitter):
    """FITC (Snelson & Ghahramani 2006) as a dense GP: K~ = Q + diag(Kff - Q) + sn^2 I with
    Q = Kfu (Kuu + jitter I)^-1 Kuf; the latent prediction uses Q*f and q**."""
    Kuu = se(Z, Z, ell, sf) + jitter * np.eye(len(Z))
    Kuf, Kus = se(Z, X, ell, sf), se(Z, Xs, ell, sf)
    Q = Kuf.T @ np.linalg.solve(Kuu, Kuf)
    Kt = Q + np.diag(np.maximum(sf**2 - np.diag(Q), 0.0) + sn**2)
    Qsf = Kus.T @ np.linalg.solve(Kuu, Kuf)
    r = y - c
    mean = c + Qsf @ np.linalg.solve(Kt, r)
    var = sf**2 - np.einsum("ij,ji->i", Qsf, np.linalg.solve(Kt, Qsf.T))
    return mean, var, gaussian_nlml(Kt, r)


def test_fitc_inducing_inputs_are_positions_in_nm(server):
    """FITC: SessionInfo.inducing_inputs are the learned inducing inputs in nm, in the grid's
    coordinates (origin included); Kuu carries a jitter of 1e-6 sf^2."""
    info, pred, pts, X, y, last, line_pts = scan(server, method="fitc")
    h = info.last_fit.hyperparameters
    ell, sf, sn, c = np.array([h["ell"]] * 2), h["sf"], h["sn"], h["mean"]
    Z = info.inducing_inputs
    assert Z.shape == (round(info.config.inducing_ratio * info.active_points), 2)
    jitter = 1e-6 * sf**2
    mean, var, nlml = fitc_dense(X, y, Z, ell, sf, sn, c, pts, jitter)
    assert rel(pred.mean - c, mean - c) < 1e-9, rel(pred.mean - c, mean - c)
    assert rel(pred.variance, var) < 1e-7, rel(pred.variance, var)
    assert pred.noise_variance == pytest.approx(sn**2, rel=1e-12)
    assert info.last_fit.nlml == pytest.approx(nlml, rel=1e-9, abs=1e-8)
    mean_line, _, _ = fitc_dense(X, y, Z, ell, sf, sn, c, line_pts, jitter)
    assert rel(last.mean - c, mean_line - c) < 1e-9
    # Positions relative to the grid's origin would be a different model.
    m_rel, _, _ = fitc_dense(X, y, Z + np.array(ORIGIN), ell, sf, sn, c, pts, jitter)
    assert rel(pred.mean - c, m_rel - c) > 0.05


def test_fitc_with_fixed_inducing_inputs_reports_them_in_the_config_only(server):
    """With config.inducing_inputs given, the model uses exactly those (nm) and
    SessionInfo.inducing_inputs is empty (as the proto now says)."""
    Zf = np.column_stack([np.linspace(ORIGIN[0], ORIGIN[0] + 37.5, 8), np.full(8, ORIGIN[1] + 9.0)])
    info, pred, pts, X, y, last, _ = scan(server, method="fitc", inducing_inputs=Zf)
    assert info.inducing_inputs.shape == (0, 2)
    Z = np.array([(p.x, p.y) for p in info.config.inducing_inputs])
    assert np.array_equal(Z, Zf)
    h = info.last_fit.hyperparameters
    ell, sf, sn, c = np.array([h["ell"]] * 2), h["sf"], h["sn"], h["mean"]
    mean, var, nlml = fitc_dense(X, y, Z, ell, sf, sn, c, pts, 1e-6 * sf**2)
    assert rel(pred.mean - c, mean - c) < 1e-9, rel(pred.mean - c, mean - c)
    assert rel(pred.variance, var) < 1e-7
    assert info.last_fit.nlml == pytest.approx(nlml, rel=1e-9, abs=1e-8)


def test_exact_ard_hyperparameters_units_and_axis_order(server):
    """The exact GP with an ARD kernel checks the hyperparameters alone: ell_x, ell_y in nm (x
    first), sf, sn and mean in volts, and the variance is the latent one (noise apart)."""
    info, pred, pts, X, y, last, _ = scan(server, method="exact", kernel="ard")
    assert info.inducing_inputs.shape == (0, 2)
    h = info.last_fit.hyperparameters
    assert set(h) == {"ell_x", "ell_y", "sf", "sn", "mean"}, h
    ell, sf, sn, c = np.array([h["ell_x"], h["ell_y"]]), h["sf"], h["sn"], h["mean"]
    K = se(X, X, ell, sf) + sn**2 * np.eye(len(X))
    Ks = se(pts, X, ell, sf)
    r = y - c
    mean = c + Ks @ np.linalg.solve(K, r)
    var = sf**2 - np.einsum("ij,ji->i", Ks, np.linalg.solve(K, Ks.T))
    assert rel(pred.mean - c, mean - c) < 1e-9, rel(pred.mean - c, mean - c)
    assert rel(pred.variance, var) < 1e-7, rel(pred.variance, var)
    assert pred.noise_variance == pytest.approx(sn**2, rel=1e-12)
    assert info.last_fit.nlml == pytest.approx(gaussian_nlml(K, r), rel=1e-9, abs=1e-8)
    # The length-scales really are per axis, x first: swapped they give another model.
    assert abs(np.log(ell[0] / ell[1])) > 0.05, ell
    Ks_sw = se(pts, X, ell[::-1], sf)
    K_sw = se(X, X, ell[::-1], sf) + sn**2 * np.eye(len(X))
    m_sw = c + Ks_sw @ np.linalg.solve(K_sw, r)
    assert rel(pred.mean - c, m_sw - c) > 1e-3


def test_fitc_learned_inducing_inputs_slide_with_the_active_window(server):
    """As the proto says: when the window slides by a line, the learned inducing inputs move by
    pitch_y in y (x unchanged); with optimize = false nothing else moves them."""
    img = surface()
    with sq.Client(server.grpc_addr) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, PITCH_X, PITCH_Y, origin=ORIGIN,
                                                    method="fitc", optimize=False, active_lines=3))
        zs = []
        with s.scan() as stream:
            for j in range(6):
                stream.send_line(j, img[j])
                stream.next_prediction(kind="provisional", target_line=j + 1, timeout=10)
                if j >= 2:  # the window is full (3 lines, 48 points): m stays 16
                    zs.append(s.info().inducing_inputs)
        s.close()
    for a, b in zip(zs, zs[1:]):
        assert a.shape == b.shape == (16, 2)
        assert np.array_equal(b[:, 0], a[:, 0])
        assert np.allclose(b[:, 1] - a[:, 1], PITCH_Y, rtol=0, atol=1e-12)

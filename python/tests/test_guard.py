"""The server's guard on served values, through the Python client: under lag configs it accepts,
whatever they claim about the ESC, nothing served leaves the envelope the session reports."""

from __future__ import annotations

import numpy as np
import pytest

import sqdm_learner as sq

PIXELS, LINES = 256, 12


def smooth(k: int) -> np.ndarray:
    """Smooth lines within +-0.7 V: what a microscope measures when its ESC tracks the surface."""
    x = np.arange(PIXELS) / PIXELS
    return 0.4 * np.sin(6.0 * x + 0.3 * k) + 0.2 * np.cos(2.0 * x - 0.5 * k)


@pytest.mark.parametrize("dwell, tau", [(1.0366e-8, 1.0), (0.02, 0.04)])
def test_a_mis_stated_lag_serves_nothing_outside_the_envelope(server, dwell, tau):
    with sq.Client(server.grpc_addr) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, dip="v_plus", optimize=False,
                                                    pixel_dwell_s=dwell, esc_tau_s=tau))
        served = None
        with s.scan() as stream:
            for k in range(LINES - 1):
                line = smooth(k)
                stream.send_line(k, line, feedforward=served)
                p = stream.next_prediction(kind="provisional", target_line=k + 1, timeout=60)
                info = s.info()
                assert info.envelope_v is not None
                lo, hi = info.envelope_v
                assert np.all(np.isfinite(p.mean)) and np.all(np.isfinite(p.variance))
                assert lo <= p.mean.min() and p.mean.max() <= hi, (k, p.mean.min(), p.mean.max(), lo, hi)
                assert np.abs(p.mean - line).max() <= info.max_step_v + 1e-12
                assert np.all(p.variance >= 0)
                if p.guard != "none":
                    assert p.predictor == "measured_line"
                    np.testing.assert_array_equal(p.mean, line)
                served = p.mean
        assert np.abs(served).max() < 1.0
        assert set(info.guard_replacements) == {"non_finite_mean", "variance", "envelope", "step"}
        s.close()


def test_bias_limits_are_kept_and_a_bad_pair_is_refused_by_name(server):
    with sq.Client(server.grpc_addr) as client:
        with pytest.raises(sq.InvalidArgument) as e:
            client.create_session(sq.session_config(16, LINES, 2.5, bias_limits_v=(0.5, 0.2)))
        assert "bias_min_v" in e.value.details
        s = client.create_session(sq.session_config(16, LINES, 2.5, optimize=False, feedforward="gp",
                                                    bias_limits_v=(0.0, 0.3)))
        ramp = 0.1 + 0.02 * np.arange(16)
        with s.scan() as stream:
            stream.send_line(0, ramp)
            p = stream.next_prediction(kind="provisional", target_line=1, timeout=30)
        assert 0.0 <= p.mean.min() and p.mean.max() <= 0.3
        pr = s.predict([[15 * 2.5, 0.0], [2 * 2.5, 0.0]])
        assert pr.guard == ("envelope", "none"), pr
        assert pr.mean[0] == 0.3
        assert s.info().envelope_v == (0.0, 0.3)
        s.close()

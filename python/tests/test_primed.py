"""Priming a session with another (the other dip of the same image), through the Python client:
by the other session, by a map, and refused without the other session's token."""

from __future__ import annotations

import numpy as np
import pytest

import sqdm_learner as sq

PIXELS, LINES = 32, 10


def first_dip(k: int) -> np.ndarray:
    """One line of a smooth map of ~0.15 V, changing by ~10 mV a line."""
    x = np.arange(PIXELS, dtype=np.float64)
    return -1.0 + 0.15 * np.exp(-((x - 12.0) ** 2 + (k - 4.0) ** 2) / 30.0) + 0.002 * x


def second_dip(k: int) -> np.ndarray:
    """The other dip: an affine map of the first."""
    return 1.5 * first_dip(k) + 3.2


def config() -> sq.SessionConfig:
    return sq.session_config(PIXELS, LINES, 1.0, optimize=False)


def scanned(client: sq.Client, line) -> sq.Session:
    s = client.create_session(config())
    with s.scan() as stream:
        for k in range(LINES):
            stream.send_line(k, line(k))
            if k + 1 < LINES:
                stream.next_prediction(kind="provisional", target_line=k + 1, timeout=60)
    return s


def line_1_from(session: sq.Session) -> sq.LinePrediction:
    with session.scan() as stream:
        stream.send_line(0, second_dip(0))
        return stream.next_prediction(kind="provisional", target_line=1, timeout=60)


def test_a_session_primed_by_another_predicts_line_1_from_its_map(server):
    with sq.Client(server.grpc_addr) as client:
        first = scanned(client, first_dip)
        primed = client.create_session(config(), prior=first)
        p = line_1_from(primed)
        assert p.predictor == sq.Predictor.PRIOR
        # The map's change, scaled, on the line measured: exact for an affine pair but for the
        # scale's shrinkage towards 1 on one line's changes.
        assert np.abs(p.mean - second_dip(1)).max() < 2e-3
        info = primed.info()
        assert info.prior is not None and info.prior.status == "in_use"
        assert abs(info.prior.scale - 1.5) < 0.1
        assert info.prior.lines_served == 1
        assert info.config.prior.source_session_id == first.id
        # A session without a prior reports none.
        assert first.info().prior is None


def test_a_map_primes_too_and_nan_marks_what_was_not_measured(server):
    with sq.Client(server.grpc_addr) as client:
        m = np.array([first_dip(k) for k in range(LINES)])
        m[LINES - 1] = np.nan
        primed = client.create_session(config(), prior_map=m)
        assert primed.config.prior.valid_pixels == PIXELS * (LINES - 1)
        assert line_1_from(primed).predictor == sq.Predictor.PRIOR
        with pytest.raises(sq.InvalidInput):
            client.create_session(config(), prior_map=m[:, :4])


def test_priming_needs_the_other_sessions_token(server):
    with sq.Client(server.grpc_addr) as client:
        first = scanned(client, first_dip)
        with pytest.raises(sq.PermissionDenied) as e:
            client.create_session(config(), prior=(first.id, "not-its-token"))
        assert "prior_session.token" in e.value.details
        other = sq.session_config(PIXELS + 1, LINES, 1.0)
        with pytest.raises(sq.InvalidArgument) as e:
            client.create_session(other, prior=first)
        assert "prior_session.session_id" in e.value.details

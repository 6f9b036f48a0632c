"""Reconnect and resume of the Scan stream, against the real server: a connection reset in
transit, a server restart that keeps its sessions (--data-dir), one that does not, and a server
that stays away. Every wait is bounded by the ReconnectPolicy or an explicit timeout."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

import sqdm_learner as sq
from conftest import port_of

PIXELS, LINES = 16, 12
FAST = sq.ReconnectPolicy(initial_delay=0.05, max_delay=0.5, max_attempts=40, deadline=20.0)


def surface(seed: int = 2) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.arange(PIXELS) * 2.5
    return np.array([-0.6 + 0.03 * np.sin(x / 6.0 + j / 3.0) + rng.normal(0, 1e-3, PIXELS) for j in range(LINES)])


def collect_until_provisional(stream: sq.ScanStream, target_line: int, timeout: float) -> list[sq.ScanEvent]:
    """Events up to and including the provisional prediction of `target_line`."""
    events: list[sq.ScanEvent] = []
    deadline = time.monotonic() + timeout
    while True:
        ev = stream.next(max(0.0, deadline - time.monotonic()))
        events.append(ev)
        if isinstance(ev, sq.LinePrediction) and ev.kind == "provisional" and ev.target_line == target_line:
            return events


def test_reset_connection_resumes_after_lines_received(server, cut_proxy):
    """The TCP connection is reset between lines 3 and 4 (the server keeps running): the stream
    re-opens through the same address, ScanOpened says 4 lines are held, and exactly line 4 (sent
    into the broken stream) goes again; the scan then carries on."""
    proxy = cut_proxy(server.grpc_addr)
    img = surface()
    with sq.Client(proxy.addr, reconnect=FAST) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False))
        with s.scan() as stream:
            for j in range(4):
                stream.send_line(j, img[j])
                collect_until_provisional(stream, j + 1, 10)
            proxy.cut()
            stream.send_line(4, img[4])
            events = collect_until_provisional(stream, 5, 20)
            resumed = [e for e in events if isinstance(e, sq.Resumed)]
            assert len(resumed) == 1, events
            assert resumed[0].lines_received == 4 and resumed[0].last_line_index == 3
            assert resumed[0].resent == (4,), resumed[0]
            assert stream.reconnects == 1 and proxy.accepted >= 2
            for j in range(5, 8):
                stream.send_line(j, img[j])
                collect_until_provisional(stream, j + 1, 10)
        info = s.info()
        assert info.lines_received == 8 and info.last_line_index == 7
        s.close()


def test_server_restart_with_data_dir_resumes(start_server, tmp_path):
    """The server is stopped (SIGTERM: it ends the stream with OK) while line 3 is sent, and a new
    one comes up on the same address with the same --data-dir: the stream resumes and resends
    line 3, and the session holds every line."""
    data = tmp_path / "data"
    a = start_server("--data-dir", str(data))
    port = port_of(a.grpc_addr)
    img = surface(3)
    with sq.Client(f"127.0.0.1:{port}", reconnect=FAST) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False))
        with s.scan() as stream:
            for j in range(3):
                stream.send_line(j, img[j])
                collect_until_provisional(stream, j + 1, 10)
            assert a.stop() == 0
            stream.send_line(3, img[3])  # the server is down
            b = start_server("--data-dir", str(data), grpc_port=port)
            events = collect_until_provisional(stream, 4, 25)
            resumed = [e for e in events if isinstance(e, sq.Resumed)]
            assert len(resumed) == 1, events
            assert resumed[0].lines_received == 3 and resumed[0].resent == (3,)
        info = s.info()
        assert info.lines_received == 4 and info.last_line_index == 3
        s.close()
    assert b.stop() == 0


def test_restart_without_data_dir_is_scan_closed_not_a_retry_loop(start_server):
    """A restarted server without --data-dir has lost the session: the stream reports NOT_FOUND
    as ScanClosed at once instead of retrying until the policy runs out."""
    a = start_server()
    port = port_of(a.grpc_addr)
    with sq.Client(f"127.0.0.1:{port}", reconnect=FAST) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False))
        stream = s.scan()
        stream.send_line(0, surface()[0])
        collect_until_provisional(stream, 1, 10)
        assert a.stop() == 0
        start_server(grpc_port=port)
        with pytest.raises(sq.ScanClosed) as e:
            while True:
                stream.next(25)
        assert not isinstance(e.value, sq.ReconnectFailed)
        assert isinstance(e.value.cause, sq.NotFound), e.value
        with pytest.raises(sq.ScanClosed):  # and stays closed
            stream.next(1)
        stream.close()


def test_server_that_stays_away_gives_reconnect_failed_within_the_bounds(start_server, monkeypatch):
    """The server stops and its address stays dead: the stream gives up with ReconnectFailed
    after at most the policy's attempts, each backoff at most its max_delay (counted, not timed:
    the client's sleeps are recorded)."""
    a = start_server()
    policy = sq.ReconnectPolicy(initial_delay=0.05, max_delay=0.2, max_attempts=10, deadline=2.0)
    with sq.Client(a.grpc_addr, reconnect=policy) as client:
        s = client.create_session(sq.session_config(PIXELS, LINES, 2.5, optimize=False))
        stream = s.scan()
        stream.send_line(0, surface()[0])
        collect_until_provisional(stream, 1, 10)
        assert a.stop() == 0
        sleeps: list[float] = []
        real_sleep = time.sleep
        monkeypatch.setattr(time, "sleep", lambda s: (sleeps.append(s), real_sleep(s))[1])
        # A bounded wait: the give-up is the event; a client retrying on would time out here.
        with pytest.raises(sq.ReconnectFailed) as e:
            while True:
                stream.next(15)
        monkeypatch.undo()
        assert isinstance(e.value.cause, sq.Unavailable), e.value
        m = re.search(r"(\d+) attempts in", str(e.value))
        assert m, e.value
        attempts = int(m.group(1))
        assert 1 <= attempts <= policy.max_attempts, e.value
        backoffs = [s for s in sleeps if s > 0]
        assert len(backoffs) <= attempts, (backoffs, attempts)
        assert all(s <= policy.max_delay for s in backoffs), backoffs
        assert sum(backoffs) <= policy.deadline, backoffs
        stream.close()

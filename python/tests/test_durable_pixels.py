"""Durable pixels, against the real server: a scan streamed in chunks survives a connection reset
and a SIGKILL of the server (on its --data-dir) in the middle of a line. The stream resends the
pixels ``ScanOpened`` says the server lacks; every answer after the fault equals the one an
uninterrupted session of the same config gets, within 1e-9. Every wait is bounded."""

from __future__ import annotations

import time

import numpy as np

import sqdm_learner as sq

PIXELS, LINES = 16, 9
FAULT_LINE = 5
ACKED_CHUNKS = 4
FAST = sq.ReconnectPolicy(initial_delay=0.05, max_delay=0.5, max_attempts=60, deadline=30.0)


def config() -> object:
    return sq.session_config(
        PIXELS, LINES, 1.0, method="fitc", kernel="ard", active_lines=3, optimize=False, seed=7, feedforward="gp",
        initial=sq.Hyperparameters(length_scales=(4.0, 4.0), signal_std=0.3, noise_std=0.01, mean=-1.0),
    )


def surface() -> np.ndarray:
    x = np.arange(PIXELS, dtype=float)
    return np.array([-1.0 + 0.003 * y + 0.3 * np.exp(-((x - 6) ** 2 + (y - 3) ** 2) / 30)
                     - 0.2 * np.exp(-((x - 12) ** 2 + (y - 6) ** 2) / 20) for y in range(LINES)])


IMG = surface()


def chunks(k: int) -> list[tuple[int, int]]:
    """(first, end) of the chunks of a line: 1, 2, 3, 1, ... pixels."""
    out, i, size = [], 0, 1
    while i < PIXELS:
        end = min(i + size, PIXELS)
        out.append((i, end))
        i, size = end, size % 3 + 1
    return out


def send(stream: sq.ScanStream, k: int, first: int, end: int) -> None:
    stream.send_pixels(k, first, IMG[k][first:end], valid=[p != 4 for p in range(first, end)], budget_seconds=1.0)


def wait_pixels(stream: sq.ScanStream, seen: dict, k: int, end: int, *, timeout: float = 20.0) -> list:
    """Events up to the PixelPrediction of line ``k`` at ``end`` (and, at the line's end, its
    provisional prediction), pixel predictions recorded in ``seen`` by (line, first pixel)."""
    events: list = []
    deadline = time.monotonic() + timeout
    got = False
    while True:
        ev = stream.next(max(0.0, deadline - time.monotonic()))
        events.append(ev)
        if isinstance(ev, sq.LineRejected):
            raise AssertionError(f"rejected: {ev}")
        if isinstance(ev, sq.PixelPrediction):
            seen[(ev.line_index, ev.first_pixel)] = ev
            got = got or (ev.line_index, ev.first_pixel) == (k, end)
        if got and (end < PIXELS or k == LINES - 1):
            return events
        if got and isinstance(ev, sq.LinePrediction) and ev.kind == "provisional" and ev.source_line == k:
            return events


def scan_to(stream: sq.ScanStream, seen: dict, upto: int) -> None:
    for k in range(2):
        stream.send_line(k, IMG[k], budget_seconds=1.0)
        stream.next_prediction(kind="provisional", target_line=k + 1, timeout=20)
    for k in range(2, upto):
        for first, end in chunks(k):
            send(stream, k, first, end)
            wait_pixels(stream, seen, k, end)


def finish(stream: sq.ScanStream, seen: dict, from_chunk: int) -> None:
    for first, end in chunks(FAULT_LINE)[from_chunk:]:
        send(stream, FAULT_LINE, first, end)
        wait_pixels(stream, seen, FAULT_LINE, end)
    for k in range(FAULT_LINE + 1, LINES):
        for first, end in chunks(k):
            send(stream, k, first, end)
            if (k, end) != (LINES - 1, PIXELS):
                wait_pixels(stream, seen, k, end)
    wait_last_line(stream, seen)


def wait_last_line(stream: sq.ScanStream, seen: dict, *, timeout: float = 20.0) -> None:
    """Events up to the acknowledgement of the grid's last line (``LastLineStored``): after it the
    server holds every line."""
    deadline = time.monotonic() + timeout
    while True:
        ev = stream.next(max(0.0, deadline - time.monotonic()))
        if isinstance(ev, sq.LineRejected):
            raise AssertionError(f"rejected: {ev}")
        if isinstance(ev, sq.PixelPrediction):
            seen[(ev.line_index, ev.first_pixel)] = ev
        if isinstance(ev, sq.LastLineStored) and ev.line_index == LINES - 1:
            return


def reference(addr: str) -> dict:
    seen: dict = {}
    with sq.Client(addr) as client:
        s = client.create_session(config())
        with s.scan() as stream:
            scan_to(stream, seen, FAULT_LINE)
            finish(stream, seen, 0)
        s.close()
    return seen


def assert_same(seen: dict, ref: dict, start: tuple[int, int]) -> int:
    compared = 0
    for key, p in seen.items():
        if key < start:
            continue
        r = ref[key]
        assert p.points_used == r.points_used, key
        for a, b in ((p.current_mean, r.current_mean), (p.current_variance, r.current_variance),
                     (p.next_mean, r.next_mean), (p.next_variance, r.next_variance)):
            assert np.array_equal(a.shape, b.shape), key
            assert np.max(np.abs(a - b), initial=0.0) <= 1e-9, (key, np.max(np.abs(a - b)))
        compared += 1
    return compared


def test_a_reset_mid_line_resends_only_the_pixels_the_server_lacks(server, cut_proxy):
    """The connection is reset with chunks of line 5 in flight; the server keeps the line in
    progress, and the resumed stream sends only the pixels after ``pixels_received``."""
    ref = reference(server.grpc_addr)
    proxy = cut_proxy(server.grpc_addr)
    seen: dict = {}
    with sq.Client(proxy.addr, reconnect=FAST) as client:
        s = client.create_session(config())
        with s.scan() as stream:
            scan_to(stream, seen, FAULT_LINE)
            fault = chunks(FAULT_LINE)
            for first, end in fault[:ACKED_CHUNKS]:
                send(stream, FAULT_LINE, first, end)
                wait_pixels(stream, seen, FAULT_LINE, end)
            acked = fault[ACKED_CHUNKS - 1][1]
            proxy.cut()
            for first, end in fault[ACKED_CHUNKS:ACKED_CHUNKS + 3]:
                send(stream, FAULT_LINE, first, end)
            sent_to = fault[ACKED_CHUNKS + 2][1]
            # The stream resumes; the answer at sent_to comes from the resend (or from the old
            # stream, if the server got everything before the reset: then nothing is resent).
            deadline = time.monotonic() + 30
            resumed = None
            while resumed is None:
                ev = stream.next(max(0.0, deadline - time.monotonic()))
                if isinstance(ev, sq.PixelPrediction):
                    seen[(ev.line_index, ev.first_pixel)] = ev
                if isinstance(ev, sq.Resumed):
                    resumed = ev
            assert resumed.line_in_progress == FAULT_LINE, resumed
            assert acked <= resumed.pixels_received <= sent_to, resumed
            if resumed.pixels_received < sent_to:
                assert resumed.resent_pixels == (FAULT_LINE, resumed.pixels_received,
                                                 sent_to - resumed.pixels_received), resumed
                wait_pixels(stream, seen, FAULT_LINE, sent_to)
            else:
                assert resumed.resent_pixels is None, resumed
            finish(stream, seen, ACKED_CHUNKS + 3)
        info = s.info()  # the last line was acknowledged in finish()
        assert info.lines_received == LINES
        s.close()
    assert assert_same(seen, ref, (FAULT_LINE, sent_to + 1)) >= 10


def test_a_sigkill_mid_line_loses_no_acknowledged_pixel(start_server, tmp_path):
    """The server is SIGKILLed with a chunk of line 5 in flight and comes back on its data dir:
    it holds the lines completed by chunks but none of the line in progress; the resumed stream
    sends the line so far again (acknowledged pixels and the one in flight) as one chunk, and
    the scan then goes on as an uninterrupted one."""
    data = tmp_path / "data"
    a = start_server("--data-dir", str(data))
    addr = a.grpc_addr
    port = int(addr.rsplit(":", 1)[1])
    seen: dict = {}
    with sq.Client(addr, reconnect=FAST) as client:
        s = client.create_session(config())
        with s.scan() as stream:
            scan_to(stream, seen, FAULT_LINE)
            fault = chunks(FAULT_LINE)
            for first, end in fault[:ACKED_CHUNKS]:
                send(stream, FAULT_LINE, first, end)
                wait_pixels(stream, seen, FAULT_LINE, end)
            acked = fault[ACKED_CHUNKS - 1][1]
            send(stream, FAULT_LINE, *fault[ACKED_CHUNKS])
            a.kill()  # SIGKILL
            b = start_server("--data-dir", str(data), grpc_port=port)
            sent_to = fault[ACKED_CHUNKS][1]
            # The chunk in flight may still be answered by the dying server; the resend's
            # answer comes after Resumed.
            deadline = time.monotonic() + 40
            r = None
            while r is None:
                ev = stream.next(max(0.0, deadline - time.monotonic()))
                if isinstance(ev, sq.Resumed):
                    r = ev
            wait_pixels(stream, seen, FAULT_LINE, sent_to)
            assert r.lines_received == FAULT_LINE and r.line_in_progress == -1, r
            assert r.resent_pixels == (FAULT_LINE, 0, sent_to) and sent_to > acked, r
            finish(stream, seen, ACKED_CHUNKS + 1)
        info = s.info()  # the last line was acknowledged in finish()
        assert info.lines_received == LINES
        s.close()
    ref = reference(b.grpc_addr)
    assert assert_same(seen, ref, (FAULT_LINE, sent_to)) >= 10

#!/usr/bin/env python3
"""A starting point for the microscope control PC: one scan through sqdm-learner.

It shows the whole life of a session: create it, open the Scan stream, send each forward-scan
line, read the PROVISIONAL prediction of the next line (sent at once) and the REFINED one (sent
after the hyperparameter fit, within the line's budget), look at the session, close it. Replace
`synthetic_surface` and the loop body with the controller's real lines.

    pip install ./python              # the sqdm_learner package (from the repository root)
    python examples/python/sqdm_client.py --target 127.0.0.1:50051 --pixels 16 --lines 12

If the connection drops mid-scan the stream resumes by itself (the server must keep sessions,
`--data-dir`, to survive its own restart); `Resumed` events say so. Behind the Kubernetes router
every call carries `x-sqdm-session-id` (the package does it). `--api-key` (or $SQDM_API_KEY) is
sent as `authorization: Bearer <key>`; `--tls`/`--ca` for a TLS listener.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

import sqdm_learner as sq


def synthetic_surface(pixels: int, lines: int, pitch: float, seed: int = 1) -> np.ndarray:
    """V-(x, y) in volts, shape (lines, pixels): a smooth landscape around -0.6 V plus 1 mV
    measurement noise, a stand-in for the dip position an extremum-seeking controller reports."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid(np.arange(lines) * pitch, np.arange(pixels) * pitch, indexing="ij")
    v = -0.6 + 0.05 * np.sin(2 * np.pi * x / 30.0) * np.cos(2 * np.pi * y / 45.0)
    v += 0.02 * np.exp(-((x - 20.0) ** 2 + (y - 15.0) ** 2) / 50.0)
    return v + rng.normal(0.0, 0.001, v.shape)


@dataclass
class ScanResult:
    session: sq.Session
    predictions: list[sq.LinePrediction] = field(default_factory=list)  # in arrival order
    rejected: list[sq.LineRejected] = field(default_factory=list)
    resumed: list[sq.Resumed] = field(default_factory=list)
    missing_refined: list[int] = field(default_factory=list)  # target lines without a refined one
    info: sq.SessionInfo | None = None  # after the last line


def run_scan(
    client: sq.Client,
    image: np.ndarray,
    *,
    pitch: float = 2.5,
    method: str = "fitc",
    budget_seconds: float = 2.0,
    max_evaluations: int = 40,
    seed: int = 7,
    close: bool = True,
    log: Callable[[str], None] = print,
) -> ScanResult:
    """Scans `image` (lines x pixels, volts) line by line through one session, as the 2DOF
    controller would: after each line it reads the provisional prediction of the next line, then
    waits (at most the line's budget plus a margin) for the refined one before the next line. On
    the microscope that wait is the backward scan."""
    lines, pixels = image.shape
    config = sq.session_config(pixels, lines, pitch, method=method, dip="v_minus",
                               max_evaluations=max_evaluations, seed=seed, label="python example")
    session = client.create_session(config)
    result = ScanResult(session)
    log(f"session {session.id}: {pixels} x {lines} px, {method}, budget {budget_seconds:g} s/line")

    def other(ev: sq.ScanEvent) -> None:
        if isinstance(ev, sq.LineRejected):
            result.rejected.append(ev)
            log(f"line {ev.line_index} rejected: {ev.code.name}: {ev.message}")
        elif isinstance(ev, sq.Resumed):
            result.resumed.append(ev)
            log(f"stream resumed (server holds {ev.lines_received} lines; resent {list(ev.resent)})")

    with session.scan() as stream:
        log(f"stream open; server holds {stream.opened.lines_received} lines")
        for j, row in enumerate(image):
            stream.send_line(j, row, budget_seconds=budget_seconds)
            if j + 1 >= lines:
                break  # nothing is predicted beyond the grid
            refined = False
            while not refined:
                try:
                    p = stream.next_prediction(target_line=j + 1, timeout=budget_seconds + 10.0, on_other=other)
                except sq.ResponseTimeout as e:
                    log(f"line {j}: {e}")
                    result.missing_refined.append(j + 1)
                    break
                result.predictions.append(p)
                fit = f", fit {p.fit.fit_seconds:.3f} s / {p.fit.evaluations} evals" if p.fit else ""
                log(f"line {p.source_line} -> {p.target_line}: {p.kind:11s} v{p.model_version} "
                    f"mean[0]={p.mean[0]:+.4f} V sd[0]={p.std[0] * 1e3:.2f} mV{fit}")
                refined = p.kind == "refined"
    result.info = session.info()
    log(f"GetSession: {result.info.state}, {result.info.lines_received} lines, model v{result.info.model_version}, "
        f"hyperparameters {result.info.last_fit.hyperparameters}")
    if close:
        session.close()
        log("session closed")
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--target", default=os.environ.get("SQDM_TARGET", "127.0.0.1:50051"))
    ap.add_argument("--api-key", default=os.environ.get("SQDM_API_KEY"))
    ap.add_argument("--tls", action="store_true", help="the server listens with TLS")
    ap.add_argument("--ca", type=Path, help="PEM certificate to trust (implies --tls)")
    ap.add_argument("--method", default="fitc", help="fitc, ssgpr, exact, sod_sliding_window, ...")
    ap.add_argument("--pixels", type=int, default=16)
    ap.add_argument("--lines", type=int, default=12)
    ap.add_argument("--pitch", type=float, default=2.5, help="nm between pixels and lines")
    ap.add_argument("--budget", type=float, default=2.0, help="fit budget per line, seconds")
    args = ap.parse_args(argv)
    ca = args.ca.read_bytes() if args.ca else None
    try:
        with sq.Client(args.target, api_key=args.api_key, tls=args.tls, root_certificates=ca) as client:
            client.wait_ready(10)
            image = synthetic_surface(args.pixels, args.lines, args.pitch)
            result = run_scan(client, image, pitch=args.pitch, method=args.method, budget_seconds=args.budget)
    except (sq.SqdmError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0 if result.predictions and not result.rejected else 1


if __name__ == "__main__":
    sys.exit(main())

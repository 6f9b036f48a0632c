#!/usr/bin/env python3
"""Memory per session of a real `sqdm-learner serve`, measured (deploy/README.md, "Scale").

Starts the binary on loopback (in memory, no --data-dir), reads its resident set (VmRSS from
/proc/PID/status), creates S sessions of an R1 (63 x 63) or R2 (200 x 200) grid with the server's
defaults (FITC, 5 active lines, inducing ratio 1/3), sends every line of each and waits for each
line's provisional prediction, then reads VmRSS again. Per session = (after - before) / S.
optimize=false keeps the fits out of it (their scratch memory belongs to the fit workers, not
to sessions, and is counted in the peak VmHWM). Prints one JSON object per grid size.

    python scripts/session_memory.py --bin target/debug/sqdm-learner --sessions 8 [--fit-cpu]

--fit-cpu also reports the server's CPU time (utime + stime, so other load on the machine does
not inflate it) for one fit at each size, with the defaults (optimize on).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np

import sqdm_learner as sq


def rss_kib(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0])
    return out


def cpu_s(pid: int) -> float:
    """utime + stime of the process, s (CPU time: unaffected by other load on the machine)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def fit_cpu(bin_: str, pixels: int, lines: int = 6) -> dict:
    """CPU seconds of the server for the fit after line `lines-1` of a `pixels` grid with the
    server's defaults (optimize on, FITC, 5 active lines), with a budget long enough not to cut it."""
    port, http = free_port(), free_port()
    p = subprocess.Popen([bin_, "serve", "--grpc-addr", f"127.0.0.1:{port}", "--http-addr", f"127.0.0.1:{http}",
                          "--fit-threads", "1", "--session-rate", "0"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with sq.Client(f"127.0.0.1:{port}") as c:
            c.wait_ready(30)
            rng = np.random.default_rng(2)
            x = np.arange(pixels) * 0.05
            s = c.create_session(sq.session_config(pixels, pixels, 0.05))
            out = {}
            with s.scan() as st:
                for j in range(lines):
                    row = -0.6 + 0.05 * np.sin(x / 0.4 + j / 3.0) + 0.002 * rng.standard_normal(pixels)
                    t0 = cpu_s(p.pid)
                    st.send_line(j, row, budget_seconds=600.0)
                    ref = st.next_prediction(kind="refined", target_line=j + 1, timeout=900)
                    out = {"pixels": pixels, "after_line": j, "fit_cpu_s": round(cpu_s(p.pid) - t0, 3),
                           "fit_wall_s": ref.fit.fit_seconds if ref.fit else None,
                           "points": ref.points_used}
            return out
    finally:
        p.terminate()
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(bin_: str, pixels: int, sessions: int) -> dict:
    port, http = free_port(), free_port()
    p = subprocess.Popen([bin_, "serve", "--grpc-addr", f"127.0.0.1:{port}", "--http-addr", f"127.0.0.1:{http}",
                          "--fit-threads", "1", "--max-sessions", str(sessions + 1), "--session-rate", "0"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with sq.Client(f"127.0.0.1:{port}") as c:
            c.wait_ready(30)
            time.sleep(0.5)
            before = rss_kib(p.pid)
            rng = np.random.default_rng(1)
            held = []
            for _ in range(sessions):
                s = c.create_session(sq.session_config(pixels, pixels, 0.05, optimize=False))
                with s.scan() as st:
                    for j in range(pixels):
                        st.send_line(j, -0.6 + 0.01 * rng.standard_normal(pixels), budget_seconds=5.0)
                        if j + 1 < pixels:
                            st.next_prediction(kind="provisional", target_line=j + 1, timeout=120)
                held.append(s)
            time.sleep(0.5)
            after = rss_kib(p.pid)
            for s in held:
                s.close()
            time.sleep(0.5)
            closed = rss_kib(p.pid)
        return {
            "pixels": pixels, "sessions": sessions,
            "rss_before_mib": before["VmRSS"] / 1024, "rss_after_mib": after["VmRSS"] / 1024,
            "per_session_mib": (after["VmRSS"] - before["VmRSS"]) / 1024 / sessions,
            "peak_mib": after["VmHWM"] / 1024, "rss_after_close_mib": closed["VmRSS"] / 1024,
        }
    finally:
        p.terminate()
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", required=True)
    ap.add_argument("--sessions", type=int, default=8)
    ap.add_argument("--pixels", type=int, nargs="+", default=[63, 200])
    ap.add_argument("--fit-cpu", action="store_true", help="also the CPU time of one fit per size")
    a = ap.parse_args()
    for px in a.pixels:
        print(json.dumps(measure(a.bin, px, a.sessions)), flush=True)
        if a.fit_cpu:
            print(json.dumps(fit_cpu(a.bin, px)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Scale figures: the load test (`sqdm-client load`) through the real Envoy, with 1, 2 and 3
replicas up behind the committed deploy/k8s/envoy.yaml (rewritten for loopback exactly as
scripts/envoy_it.py does). Replicas that are not started fail Envoy's health check, so new
sessions go to the k that are. Each replica runs with --fit-threads 1. The load average
(1 min) is read before and after each run: the machine is shared, so the figures are only as
good as it was quiet. Prints one JSON line per run.

    python scripts/envoy_scale.py --bin target/debug/sqdm-learner --client target/debug/sqdm-client \
        --envoy target/envoy-venv/bin/envoy --config deploy/k8s/envoy.yaml --work /tmp/scale
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

import sqdm_learner as sq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from envoy_it import (  # noqa: E402
    Ports, Replica, Run, envoy_health, free_port, rewrite, start_replica, wait_for)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", type=Path, required=True)
    ap.add_argument("--client", type=Path, required=True)
    ap.add_argument("--envoy", type=Path, required=True)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--hosts", default="127.0.0.2,127.0.0.3,127.0.0.4")
    ap.add_argument("--replicas", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--microscopes", type=int, default=12)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--line-period", type=float, default=0.5)
    ap.add_argument("--pixels", type=int, default=32)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    for k in a.replicas:
        run = Run(a.bin, a.envoy, a.work / f"k{k}", a.work / f"k{k}.pids")
        run.work.mkdir(exist_ok=True)
        try:
            print(json.dumps(one(run, a, k)), flush=True)
        finally:
            run.stop_all()
    return 0


def one(run: Run, a, k: int) -> dict:
    hosts = a.hosts.split(",")
    replicas = [Replica(n, h, free_port(h), free_port(h), run.work / f"data-r{n}") for n, h in enumerate(hosts)]
    ports = Ports(free_port("127.0.0.1"), free_port("127.0.0.1"), free_port("127.0.0.1"))
    cfg = rewrite(yaml.safe_load(a.config.read_text()), replicas, ports)
    (run.work / "envoy.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    for r in replicas[:k]:
        start_replica(run, r)
    run.spawn([str(a.envoy), "-c", str(run.work / "envoy.yaml"), "--base-id", str(ports.admin),
               "--log-level", "warn", "--disable-hot-restart"], run.work / "envoy.log")
    up = {r.grpc_addr for r in replicas[:k]}
    wait_for("Envoy to see the replicas up",
             lambda: {h for h, f in envoy_health(ports).items() if f == "healthy"} == up, 30)
    # Until new sessions land on every replica that is up (Envoy's workers lag its admin view).
    with sq.Client(f"127.0.0.1:{ports.grpc}") as c:
        seen: set[str] = set()
        end = time.monotonic() + 30
        while len(seen) < k and time.monotonic() < end:
            s = c.create_session(sq.session_config(8, 8, 1.0, optimize=False))
            seen.add(s.id.split("-")[0])
            s.close()
            time.sleep(0.2)
    out = run.work / "load.json"
    load_before = os.getloadavg()[0]
    subprocess.run([str(a.client), "load", "--server", f"http://127.0.0.1:{ports.grpc}",
                    "--microscopes", str(a.microscopes), "--duration", str(a.duration),
                    "--line-period", str(a.line_period), "--pixels", str(a.pixels), "--out", str(out)],
                   check=True, timeout=a.duration + 120, stdout=subprocess.DEVNULL)
    load_after = os.getloadavg()[0]
    r = json.loads(out.read_text())
    on_time = r["lines"] - r["deadlines_missed"]
    return {
        "replicas": k, "replicas_routed_to": sorted(seen), "microscopes": a.microscopes,
        "line_period_s": a.line_period, "pixels": a.pixels, "lines": r["lines"],
        "lines_per_s": round(r["lines_per_second"], 2), "refined_on_time": on_time,
        "refined_on_time_per_s": round(on_time / r["elapsed_s"], 2),
        "deadlines_missed": r["deadlines_missed"], "errors": r["errors"],
        "provisional_ms_p50_p99": r["provisional_ms"][:2], "refined_ms_p50_p99": r["refined_ms"][:2],
        "loadavg_1m_before_after": [round(load_before, 2), round(load_after, 2)],
    }


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Summarises a scripts/soak.sh run directory: summary.json and summary.md beside its inputs.

    scripts/soak_report.py OUT

- RSS: least-squares slope of the server's VmRSS over time, per server process (the restart
  starts a new one), after a warm-up (WARMUP_S, default 600 s of each process, or its first
  half if it ran shorter), as % of that process's mean RSS per hour. Target <= 2 %/h.
- Errors outside the restart window [SIGKILL, serving again + RESTART_GRACE_S (default two R2
  line periods, 27 s)]. Target 0.
- Refined predictions on time over all counted lines with a next line, and over those outside
  the restart window and the deliberate disconnect. Target >= 99 %.
- Acknowledged lines and pixels the server no longer held when a stream resumed, and lines sent
  that a session did not hold at its image's end. Target 0.
- The 1-minute load average over the run (min / mean / max): the machine may be shared.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def slope_pct_per_hour(rows: list[tuple[float, float]]) -> float | None:
    if len(rows) < 3:
        return None
    n = len(rows)
    mt = sum(t for t, _ in rows) / n
    mr = sum(r for _, r in rows) / n
    var = sum((t - mt) ** 2 for t, _ in rows)
    if var == 0 or mr == 0:
        return None
    b = sum((t - mt) * (r - mr) for t, r in rows) / var
    return 100.0 * b * 3600.0 / mr


def main() -> int:
    out = Path(sys.argv[1])
    warmup = float(os.environ.get("WARMUP_S", 600))
    grace = float(os.environ.get("RESTART_GRACE_S", 27.0))
    times = dict(
        line.split("=", 1) for line in (out / "times.env").read_text().splitlines() if "=" in line
    )
    kill, serving = float(times["kill"]), float(times["serving_again"])
    window = (kill, serving + grace)
    load = json.loads((out / "load.json").read_text())
    events = [json.loads(l) for l in (out / "events.jsonl").read_text().splitlines() if l.strip()]

    # RSS per process.
    procs: dict[str, list[tuple[float, float, float]]] = {}
    for line in (out / "rss.csv").read_text().splitlines()[1:]:
        t, pid, rss, load1, _cpu = line.split(",")
        procs.setdefault(pid, []).append((float(t), float(rss), float(load1)))
    rss = []
    for pid, rows in procs.items():
        t0, t1 = rows[0][0], rows[-1][0]
        w = warmup if t1 - t0 > 2 * warmup else (t1 - t0) / 2
        kept = [(t, r) for t, r, _ in rows if t >= t0 + w]
        rss.append({
            "pid": pid,
            "samples": len(rows),
            "span_s": round(t1 - t0, 1),
            "warmup_s": round(w, 1),
            "rss_mib_first_last_max": [round(rows[0][1] / 1024, 1), round(rows[-1][1] / 1024, 1),
                                       round(max(r for _, r, _ in rows) / 1024, 1)],
            "slope_pct_per_hour_after_warmup": slope_pct_per_hour(kept),
        })
    loads = [l for rows in procs.values() for _, _, l in rows]

    # Disconnect window of the deliberate drop: from it to its resume.
    disc = [e for e in events if e["kind"] == "disconnect"]
    disc_windows = []
    for d in disc:
        r = next((e for e in events if e["kind"] == "resume" and e.get("why") == "disconnect"
                  and e["t"] >= d["t"] and e["microscope"] == d["microscope"]), None)
        disc_windows.append((d["t"], (r["t"] if r else d["t"] + d["for_s"]) + grace))

    def outside(t: float) -> bool:
        return not (window[0] <= t <= window[1]) and not any(a <= t <= b for a, b in disc_windows)

    errors = [e for e in events if e["kind"] == "error"]
    errors_out = [e for e in errors if outside(e["t"])]
    lines = [e for e in events if e["kind"] == "line"]
    lines_out = [e for e in lines if outside(e["t"])]
    frac = lambda ls: (sum(1 for e in ls if e["on_time"]) / len(ls)) if ls else None
    resumes = [e for e in events if e["kind"] == "resume"]
    ends = [e for e in events if e["kind"] == "image_end"]
    px = [e for e in events if e["kind"] == "pixels_after_resume"]
    summary = {
        "run": {k: times[k] for k in times if k not in ("kill", "serving_again", "load_start")},
        "restart": {"serving_again_after_s": round(serving - kill, 2),
                    "window_s": [round(window[0] - float(times["load_start"]), 1),
                                 round(window[1] - float(times["load_start"]), 1)]},
        "load_average_1min": {"min": min(loads), "mean": round(sum(loads) / len(loads), 2),
                              "max": max(loads)} if loads else None,
        "rss": rss,
        "errors": {"total": len(errors), "outside_restart_and_disconnect": len(errors_out),
                   "samples_outside": [e["message"] for e in errors_out[:10]]},
        "refined_on_time": {"lines": len(lines), "fraction": frac(lines),
                            "lines_outside_windows": len(lines_out),
                            "fraction_outside_windows": frac(lines_out),
                            "pixelwise_fraction": frac([e for e in lines if e["pixelwise"]]),
                            "linewise_fraction": frac([e for e in lines if not e["pixelwise"]])},
        "lost": {"acknowledged_lines": sum(e["lines_lost"] for e in resumes),
                 "acknowledged_pixels": sum(e["lost"] for e in px),
                 "lines_missing_at_image_end": load["lines_missing_at_close"],
                 "resumes": len(resumes), "pixel_resumes_checked": len(px)},
        "images": {"ended": len(ends), "complete": sum(1 for e in ends if e.get("complete")),
                   "lines_per_image": int(times.get("image_lines", 200)),
                   "stagger": times.get("stagger", "0") == "1"},
        "pixels": {"chunks": load["pixel_chunks"], "answered_in_time": load["pixel_answered"],
                   "latency_ms_p50_p99_max": load["pixel_ms"]},
        "client": {k: load[k] for k in ("lines", "predicted_lines", "refined_on_time",
                                          "refined_late", "refined_missing", "provisional_ms",
                                          "refined_ms", "errors", "elapsed_s")},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    pct = lambda f: "n/a" if f is None else f"{100 * f:.2f} %"
    md = [
        f"# Soak: {times['microscopes']} R2 microscopes ({times['pixel_microscopes']} streaming pixels), "
        f"{float(times['duration']) / 60:.0f} min, {times['method']}, commit {times['commit']}",
        "",
        f"- Machine: {times['nproc']} cores, 1-min load average min/mean/max "
        + (f"{summary['load_average_1min']['min']}/{summary['load_average_1min']['mean']}/"
           f"{summary['load_average_1min']['max']}" if loads else "n/a"),
        f"- Images: {summary['images']['complete']} complete of {len(ends)} ended, "
        f"{summary['images']['lines_per_image']} lines each"
        + (", microscopes staggered" if summary["images"]["stagger"] else ""),
        f"- SIGKILL at +{summary['restart']['window_s'][0]} s; serving again "
        f"{summary['restart']['serving_again_after_s']} s later",
    ]
    for r in rss:
        s = r["slope_pct_per_hour_after_warmup"]
        md.append(f"- Server pid {r['pid']}: RSS first/last/max {r['rss_mib_first_last_max']} MiB over "
                  f"{r['span_s']} s; slope after {r['warmup_s']} s warm-up: "
                  + ("n/a" if s is None else f"{s:+.2f} %/h") + " (target <= 2 %/h)")
    md += [
        f"- Errors: {len(errors)} in all, {len(errors_out)} outside the restart and disconnect "
        "windows (target 0)",
        f"- Refined on time: {pct(summary['refined_on_time']['fraction'])} of {len(lines)} lines; "
        f"outside the windows {pct(summary['refined_on_time']['fraction_outside_windows'])} of "
        f"{len(lines_out)} (target >= 99 %); pixelwise {pct(summary['refined_on_time']['pixelwise_fraction'])}, "
        f"linewise {pct(summary['refined_on_time']['linewise_fraction'])}",
        f"- Lost on the server: {summary['lost']['acknowledged_lines']} acknowledged lines, "
        f"{summary['lost']['acknowledged_pixels']} acknowledged pixels over {len(resumes)} resumes "
        f"({len(px)} mid-line); lines missing at image end {load['lines_missing_at_close']} (target 0)",
        f"- Pixel chunks: {load['pixel_answered']}/{load['pixel_chunks']} answered in time, "
        f"p50/p99/max {load['pixel_ms']} ms",
    ]
    for e in errors_out[:10]:
        md.append(f"  - error outside the windows: {e['message']}")
    (out / "summary.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())

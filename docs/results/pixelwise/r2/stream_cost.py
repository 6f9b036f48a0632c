"""What streaming a line pixel by pixel cost the scan, from a `sqdm-client family --per-line`
output directory (its scans/): per completed pixelwise scan, the median and largest line's
p50 round trip x answers as a share of the line's forward scan, late answers and the largest
latency.

    python3 stream_cost.py SCANS_DIR

The per-line cost is the line's median client-measured round trip times its answers (the
report keeps p50 and max per line, not each answer), an estimate of the line's total.
"""
import glob
import json
import os
import statistics
import sys

for d in sorted(glob.glob(os.path.join(sys.argv[1], "*pixel*"))):
    with open(os.path.join(d, "report.json")) as f:
        r = json.load(f)
    name = os.path.basename(d)
    if not r["completed"]:
        print(f"{name}: aborted")
        continue
    t = r["timing"]
    forward = t["line_s"] - t["backward_s"]
    px = [l["pixelwise"] for l in r["lines"] if l.get("pixelwise")]
    cost = [p["latency_p50_s"] * p["answers"] for p in px]
    late = sum(p["late"] for p in px)
    answers = sum(p["answers"] for p in px)
    print(
        f"{name}: forward scan {forward:.3f} s; median line {1e3 * statistics.median(cost):.1f} ms"
        f" = {100 * statistics.median(cost) / forward:.2f} % of it, largest line"
        f" {100 * max(cost) / forward:.1f} %; late {late} of {answers + late};"
        f" max latency {1e3 * max(p['latency_max_s'] for p in px):.1f} ms"
    )

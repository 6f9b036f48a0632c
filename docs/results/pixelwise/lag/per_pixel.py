"""Per-pixel evidence from a `sqdm-client family --per-line` output directory (its scans/).

    python3 per_pixel.py SCANS_DIR

For each pixelwise source: in how many lines the refreshed V_FF beat the line-start prediction
(RMS error against the reference), the geo-mean ratio, answers and late answers. Then, against
the line-wise source it starts from (same case, same scan time, lines both scanned): the
line-start prediction's and the refreshed V_FF's RMS error over the line-wise source's.
"""
import collections
import json
import math
import os
import sys

root = sys.argv[1]


def load(d):
    try:
        with open(os.path.join(root, d, "report.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def source(d):
    # random-SEED-DIP-SOURCE-TIME or r1-DIP-SOURCE-TIME
    parts = d.split("-")
    return "-".join(parts[2 if parts[0] in ("r1", "r2") else 3:-1])


tot = collections.defaultdict(lambda: [0, 0, 0.0, 0, 0])
for d in sorted(os.listdir(root)):
    r = load(d)
    for ln in (r or {}).get("lines", []):
        p = ln.get("pixelwise")
        if not p or ln["line"] == 0:
            continue
        a, b = ln["ff_rms_error_v"], p["line_start_ff_rms_error_v"]
        if a > 0 and b > 0:
            t = tot[source(d)]
            t[0] += 1
            t[1] += a < b
            t[2] += math.log(a / b)
            t[3] += p["answers"]
            t[4] += p["late"]
for s, (n, better, lr, ans, late) in sorted(tot.items()):
    print(f"{s}: refreshed V_FF below the line start in {better} of {n} lines, geo-mean "
          f"{math.exp(lr / n):.2f}x; {ans} answers in time, {late} late")

for pix, base in [("fitc-pixel", "fitc"), ("robust-pixel", "robust"), ("fitc-pixel", "robust")]:
    n = lb = fb = 0
    lr = fr = 0.0
    for d in sorted(os.listdir(root)):
        if source(d) != pix:
            continue
        parts = d.split("-")
        k = 2 if parts[0] in ("r1", "r2") else 3
        a, b = load(d), load("-".join(parts[:k] + [base, parts[-1]]))
        if not a or not b:
            continue
        other = {ln["line"]: ln for ln in b["lines"]}
        for ln in a["lines"]:
            p = ln.get("pixelwise")
            if ln["line"] == 0 or not p or ln["line"] not in other:
                continue
            ls, o, ff = p["line_start_ff_rms_error_v"], other[ln["line"]]["ff_rms_error_v"], ln["ff_rms_error_v"]
            if ls > 0 and o > 0 and ff > 0:
                n += 1
                lr += math.log(ls / o)
                lb += ls < o
                fr += math.log(ff / o)
                fb += ff < o
    if n:
        print(f"{pix} against {base} ({n} lines scanned by both): line start {math.exp(lr / n):.2f}x "
              f"(below in {lb}), refreshed {math.exp(fr / n):.2f}x (below in {fb})")

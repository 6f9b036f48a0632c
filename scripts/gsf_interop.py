"""Checks our .gsf files with an independent reader and writer (the `gsffile` package).

1. A scan's exports (reference, measured, error, feedforward, and the learner's predicted mean and
   standard deviation) are read with gsffile and compared with what the scan wrote in other
   formats: surface.json (the reference map) and lines.csv (per-line RMS errors).
2. gsffile writes a V+ map; `sqdm-client scan --surface-file` scans it, and surface.json must
   hold that map.

Usage: python gsf_interop.py SQDM_CLIENT_BINARY WORKDIR
"""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
from gsffile import read_gsf, write_gsf


def fail(msg: str) -> None:
    print(f"gsf interop: FAILED: {msg}")
    sys.exit(1)


def check(cond: bool, msg: str) -> None:
    if not cond:
        fail(msg)
    print(f"gsf interop: ok: {msg}")


def run(cmd: list[str]) -> None:
    print("gsf interop: $", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, timeout=600)


def main() -> None:
    client, work = sys.argv[1], Path(sys.argv[2])
    work.mkdir(parents=True, exist_ok=True)
    out = work / "scan"
    # A small R1-like scan with the learner (FITC), long enough to complete.
    run([client, "scan", "--pixels", "16", "--scan-time", "600", "--ff", "fitc", "--out", str(out)])
    surface = json.loads((out / "surface.json").read_text())
    report = json.loads((out / "report.json").read_text())
    check(report["completed"], "the scan completed")
    w, h = surface["grid"]["width"], surface["grid"]["height"]
    pitch = surface["grid"]["pitch_x_nm"]
    key = "reference_plus" if report["dip"] == "plus" else "reference_minus"
    ref = np.array(surface[key], dtype=np.float64).reshape(h, w)

    data, meta = read_gsf(out / "reference.gsf")
    check(data.shape == (h, w), f"reference.gsf is {h} x {w} (lines x pixels)")
    check(meta["ZUnits"] == "V" and meta["XYUnits"] == "m", "units V and m")
    check(math.isclose(meta["XReal"], w * pitch * 1e-9, rel_tol=1e-6), "XReal = pixels x pitch")
    check(np.allclose(data, ref, rtol=0, atol=1e-6 * np.abs(ref).max()), "reference.gsf = surface.json's map (float32)")

    measured, _ = read_gsf(out / "measured.gsf")
    error, meta_e = read_gsf(out / "error.gsf")
    check(np.allclose(error, measured - data, atol=1e-6), "error.gsf = measured.gsf - reference.gsf")
    rows = list(csv.DictReader((out / "lines.csv").open()))
    check(len(rows) == h, "lines.csv has a row per line")
    rms = np.sqrt(np.mean((measured.astype(np.float64) - ref) ** 2, axis=1))
    want = np.array([float(r["rms_error_mv"]) * 1e-3 for r in rows])
    check(np.allclose(rms, want, rtol=1e-3, atol=3e-7), "per-line RMS of measured.gsf matches lines.csv")

    ff, _ = read_gsf(out / "feedforward.gsf")
    ff_rms = np.sqrt(np.mean((ff.astype(np.float64) - ref) ** 2, axis=1))
    want_ff = np.array([float(r["ff_rms_error_mv"]) * 1e-3 for r in rows])
    check(np.allclose(ff_rms, want_ff, rtol=1e-3, atol=3e-7), "per-line RMS of feedforward.gsf matches lines.csv")

    mean, _ = read_gsf(out / "predicted-mean.gsf")
    std, meta_s = read_gsf(out / "predicted-std.gsf")
    check(mean.shape == (h, w) and std.shape == (h, w), "prediction maps have the grid's shape")
    learned = [i for i, r in enumerate(rows) if r["ff_kind"] in ("provisional", "refined")]
    check(len(learned) >= h // 2, f"{len(learned)} of {h} lines were scanned with a learner prediction")
    check(bool(np.all(np.isfinite(mean[learned])) and np.all(std[learned] > 0)), "learned rows: finite mean, std > 0")
    check(bool(np.allclose(mean[learned], ff[learned], atol=1e-6)), "the predicted mean is the feedforward it was scanned with")
    check(bool(np.all(np.isnan(mean[0]))), "line 0 has no prediction (NaN)")
    check(meta_s["ZUnits"] == "V", "std in V")

    # 2. gsffile writes a surface, our scan reads it.
    vplus = (1.5 + 0.01 * np.sin(np.linspace(0, 3, 12))[None, :] * np.cos(np.linspace(0, 2, 10))[:, None]).astype(np.float32)
    write_gsf(work / "vplus.gsf", vplus, {"XReal": 12 * 0.05e-9, "YReal": 10 * 0.05e-9, "XYUnits": "m", "ZUnits": "V", "Title": "V+"})
    out2 = work / "from-file"
    run([client, "scan", "--surface-file", f"plus={work / 'vplus.gsf'}", "--ff", "previous", "--scan-time", "600", "--out", str(out2)])
    s2 = json.loads((out2 / "surface.json").read_text())
    check((s2["grid"]["width"], s2["grid"]["height"]) == (12, 10), "the scanned surface has the file's size")
    check(math.isclose(s2["grid"]["pitch_x_nm"], 0.05, rel_tol=1e-6), "and its pitch (0.05 nm)")
    check(np.allclose(np.array(s2["centre_plus"]).reshape(10, 12), vplus, atol=1e-7), "and its V+ map")
    check(json.loads((out2 / "report.json").read_text())["completed"], "the scan of the file completed")
    print("gsf interop: all checks passed")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""The motion correction's error against the simulator's truth, per axis,
from a `ulm reconstruct` output's motion.csv: its bias (mean), its spread
(SD), its RMS, and how alike consecutive frames' errors are (the
correlation of the error with itself 1 and 20 frames later: near 1 a slow
drift, near 0 noise from frame to frame). Prints one JSON object, in um.

Usage: bench/ulm_motion_error.py <reconstruct out>
"""
import csv
import json
import math
import sys
from pathlib import Path


def correlation(xs, lag):
    n = len(xs) - lag
    if n < 2:
        return None
    mean = sum(xs) / len(xs)
    var = sum((x - mean) ** 2 for x in xs) / len(xs)
    if var == 0:
        return None
    return sum((xs[i] - mean) * (xs[i + lag] - mean) for i in range(n)) / (n * var)


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__.strip())
    rows = list(csv.DictReader(open(Path(sys.argv[1]) / "motion.csv")))
    errors = []
    for r in rows:
        # The frames whose motion is trusted (the report's error is over the
        # frames in the maps: these, less any a gate left out).
        if r.get("trusted", "true") != "true":
            continue
        try:
            m = [float(r[k]) for k in ("dx_mm", "dy_mm", "dz_mm")]
            t = [float(r[k]) for k in ("truth_dx_mm", "truth_dy_mm", "truth_dz_mm")]
        except (KeyError, ValueError):
            continue
        if not any(math.isnan(v) for v in m + t):
            errors.append([1e3 * (m[a] - t[a]) for a in range(3)])
    if not errors:
        sys.exit("no frame with both a measured and a true motion in motion.csv")
    out = {"frames": len(errors)}
    for a, axis in enumerate("xyz"):
        xs = [e[a] for e in errors]
        mean = sum(xs) / len(xs)
        out[axis] = {
            "mean_um": mean,
            "sd_um": math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs)),
            "rms_um": math.sqrt(sum(x * x for x in xs) / len(xs)),
            "correlation_1_frame": correlation(xs, 1),
            "correlation_20_frames": correlation(xs, 20),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()

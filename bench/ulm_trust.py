#!/usr/bin/env python3
"""How well the motion's trust and the residual's "in view" separate the
frames where the landmark really is in the probe's footprint from those
where it is not, against the simulator's truth.

Usage: bench/ulm_trust.py <run folder> <ulm reconstruct out> [footprint_half_mm]

Reads <run>/frames.csv (the truth), <run>/residual/residual.csv (`ulm
residual`, as `supervisor sweep` makes it for a gate; left out when there
is none) and <out>/motion.csv.
Prints one JSON object: per class (the landmark's true lateral offset
inside or beyond footprint_half_mm, default 4.5), the residual's
reference_correlation quantiles and how many frames it counts in view;
and the motion's confidence over the frames whose motion lies within
50 um of the truth and over the rest.
"""
import csv
import json
import sys
from pathlib import Path


def quantiles(v, ps=(0.0, 0.01, 0.05, 0.5, 0.99, 1.0)):
    v = sorted(v)
    return {str(p): v[int(p * (len(v) - 1))] for p in ps} if v else {}


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__.strip())
    run, out = Path(sys.argv[1]), Path(sys.argv[2])
    half = float(sys.argv[3]) if len(sys.argv) == 4 else 4.5
    truth = {int(r["frame"]): abs(float(r["target_x"])) for r in csv.DictReader(open(run / "frames.csv"))}
    result = {"footprint_half_mm": half}
    residual = run / "residual" / "residual.csv"
    rows = list(csv.DictReader(open(residual))) if residual.exists() else []
    for name, inside in (("inside", True), ("beyond", False)):
        if not rows:
            break
        cls = [r for r in rows if (truth[int(r["frame"])] < half) == inside]
        result[f"residual_{name}"] = {
            "frames": len(cls),
            "in_view": sum(r["in_view"] == "true" for r in cls),
            "reference_correlation": quantiles([float(r["reference_correlation"]) for r in cls]),
            "in_view_offset_max_mm": max((truth[int(r["frame"])] for r in cls if r["in_view"] == "true"), default=None),
        }
    motion = [r for r in csv.DictReader(open(out / "motion.csv")) if r["truth_dx_mm"] not in ("", "NaN") and r["dx_mm"] != "NaN"]

    def error_mm(r):
        return max(abs(float(r[d + "_mm"]) - float(r["truth_" + d + "_mm"])) for d in ("dx", "dy", "dz"))

    for name, good in (("within_50um", True), ("beyond_50um", False)):
        cls = [r for r in motion if (error_mm(r) < 0.05) == good]
        result[f"motion_{name}"] = {
            "frames": len(cls),
            "trusted": sum(r["trusted"] == "true" for r in cls),
            "confidence": quantiles([float(r["confidence"]) for r in cls]),
        }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Where a run's loop latency goes, from its run folder (standard library only).

    python3 bench/loop_timing.py runs/<run>

Prints the report's headline figures, then percentiles (p50, p90, p99, max,
ms) of: acquisition to beamformed volume, volume to estimate, estimate to
arm command (register-estimates.csv, robot-commands.csv), the scanner's
publish lateness and synthesis time (acquire-frames.csv), and the CPU
budget (report.json's cpu: ms per frame and share per stage, its three
busiest threads). docs/BENCHMARKS.md (issue 18) quotes it.
"""
import csv
import json
import sys


def rows(run, name):
    with open(f"{run}/{name}", newline="") as f:
        return list(csv.DictReader(f))


def spread(values):
    v = sorted(values)
    if not v:
        return "no values"
    at = lambda p: v[min(len(v) - 1, int(p * len(v)))]
    return f"p50 {at(0.5):.2f}  p90 {at(0.9):.2f}  p99 {at(0.99):.2f}  max {v[-1]:.2f}"


def main(run):
    report = json.load(open(f"{run}/report.json"))
    heads = ["frames_acquired", "frames_dropped", "frames_processed", "in_fov_fraction"]
    print(", ".join(f"{k} {report.get(k)}" for k in heads))
    lat = report.get("loop_latency_ms") or {}
    print("loop latency ms: " + ", ".join(f"{k} {v:.2f}" for k, v in lat.items() if k != "n"))
    print(f"residual norm mean mm: {report['residual_mm']['norm']['mean']:.4f}")
    ms = lambda a, b: (int(b) - int(a)) * 1e-6
    est = rows(run, "register-estimates.csv")
    cmd = rows(run, "robot-commands.csv")
    acq = rows(run, "acquire-frames.csv")
    print("acquisition -> volume  ", spread([ms(r["t_acq_ns"], r["t_beamformed_ns"]) for r in est]))
    print("volume -> estimate     ", spread([ms(r["t_beamformed_ns"], r["t_estimated_ns"]) for r in est]))
    print("estimate -> command    ", spread([ms(r["t_estimated_ns"], r["t_command_ns"]) for r in cmd]))
    print("publish late           ", spread([float(r["late_ms"]) for r in acq]))
    print("synthesis              ", spread([float(r["synth_ms"]) for r in acq]))
    cpu = report.get("cpu")
    if not cpu:
        return
    print(f"cpu: {cpu['cores']} cores, {cpu['wall_s']:.1f} s")
    total = 0.0
    for stage, s in cpu["stages"].items():
        total += s["share"]
        busiest = sorted(s["threads"].items(), key=lambda t: -t[1]["ms_per_frame"])[:3]
        threads = ", ".join(f"{n} {t['ms_per_frame']:.2f}" for n, t in busiest)
        print(f"  {stage:<10} {s['ms_per_frame']:6.2f} ms/frame  share {s['share']:.3f}  ({threads})")
    for part in ["supervisor", "other", "idle"]:
        total += cpu[part]["share"]
        print(f"  {part:<10} {cpu[part]['ms_per_frame']:6.2f} ms/frame  share {cpu[part]['share']:.3f}")
    print(f"  shares add up to {total:.3f}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: bench/loop_timing.py RUN_DIR")
    main(sys.argv[1])

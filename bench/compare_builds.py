#!/usr/bin/env python3
"""Two builds side by side on one machine in one session: `beamform bench`,
`register bench` and the demo's report, interleaved (before, after, before,
...) so that the machine's drift falls on both. For a change that should not
change behaviour (a refactor), every figure should agree within noise.

    bench/compare_builds.py BEFORE_BIN AFTER_BIN [--repeats 3] [--demo-runs 1]
        [--out DIR] [--lock FILE]

BEFORE_BIN and AFTER_BIN are folders with release binaries (target/release
of each build). The demo runs with each build's pipelines/demo.toml
(PIPELINE_BEFORE / PIPELINE_AFTER, default: the file in the repository that
holds each folder). Prints a Markdown table: each figure's median over the
repeats for both builds and their ratio (after / before); `--out` keeps the
JSON of every run.
"""

import argparse
import fcntl
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

# The demo's figures that say whether it behaved the same: keys into report.json.
REPORT_KEYS = [
    "frames_acquired",
    "frames_dropped",
    "processed_fraction",
    "in_fov_fraction",
    "residual_mm.norm.mean",
    "residual_mm.norm.max",
    "estimate_error_mm.p50",
    "estimate_error_mm.p99",
    "loop_latency_ms.p50",
    "loop_latency_ms.p99",
    "commands.sent",
    "commands.refused",
]


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def numbers(value, prefix=""):
    """Every numeric leaf of a JSON value, by its dotted path."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from numbers(v, f"{prefix}.{k}" if prefix else k)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield prefix, float(value)


def lookup(report, dotted):
    v = report
    for part in dotted.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def demo(bin_dir, pipeline, out_dir):
    subprocess.run([os.path.join(bin_dir, "supervisor"), "start", pipeline, "--out", out_dir], check=True, capture_output=True, text=True)
    # `--out` is the run folder itself.
    with open(os.path.join(out_dir, "report.json")) as f:
        report = json.load(f)
    # The recording is gigabytes; the report is what is compared.
    try:
        os.remove(os.path.join(out_dir, "rf.bin"))
    except OSError:
        pass
    return report


def default_pipeline(bin_dir):
    repo = os.path.dirname(os.path.dirname(os.path.abspath(bin_dir)))
    return os.path.join(repo, "pipelines", "demo.toml")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--demo-runs", type=int, default=1)
    ap.add_argument("--out", default=None)
    ap.add_argument("--lock", default=os.environ.get("PIPELINE_LOCK"))
    a = ap.parse_args()
    for b in (a.before, a.after):
        for tool in ("beamform", "register", "supervisor"):
            if not os.access(os.path.join(b, tool), os.X_OK):
                sys.exit(f"{b}/{tool} is not an executable: give a folder of release binaries (cargo build --release --bins)")
    lock = open(a.lock, "w") if a.lock else None
    if lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
    out = a.out or tempfile.mkdtemp(prefix="compare-builds-")
    os.makedirs(out, exist_ok=True)
    builds = {"before": a.before, "after": a.after}
    pipelines = {"before": os.environ.get("PIPELINE_BEFORE", default_pipeline(a.before)), "after": os.environ.get("PIPELINE_AFTER", default_pipeline(a.after))}
    samples = {name: {} for name in builds}

    def keep(name, label, doc):
        with open(os.path.join(out, f"{name}-{label}.json"), "w") as f:
            json.dump(doc, f, indent=1)

    for i in range(a.repeats):
        for name, b in builds.items():
            for tool in ("beamform", "register"):
                doc = run_json([os.path.join(b, tool), "bench"])
                keep(name, f"{tool}-{i}", doc)
                for k, v in numbers(doc):
                    samples[name].setdefault(f"{tool} bench: {k}", []).append(v)
    for i in range(a.demo_runs):
        for name, b in builds.items():
            report = demo(b, pipelines[name], os.path.join(out, f"{name}-demo-{i}"))
            keep(name, f"report-{i}", report)
            for k in REPORT_KEYS:
                v = lookup(report, k)
                if v is not None:
                    samples[name].setdefault(f"demo report: {k}", []).append(v)

    print(f"{cpu_model()}, {os.cpu_count()} CPUs, {time.strftime('%Y-%m-%d')}; {a.repeats} bench runs and {a.demo_runs} demo run(s) per build, interleaved")
    print(f"before: {a.before}\nafter: {a.after}\n")
    print("| figure | before (median) | after (median) | after / before |")
    print("| --- | --- | --- | --- |")
    for k in samples["after"]:
        if k not in samples["before"]:
            print(f"| {k} | (absent) | {statistics.median(samples['after'][k]):.4g} | |")
            continue
        b, n = statistics.median(samples["before"][k]), statistics.median(samples["after"][k])
        ratio = f"{n / b:.3f}" if b else ("1" if n == 0 else "")
        print(f"| {k} | {b:.4g} | {n:.4g} | {ratio} |")
    for k in samples["before"]:
        if k not in samples["after"]:
            print(f"| {k} | {statistics.median(samples['before'][k]):.4g} | (absent) | |")
    print(f"\nJSON of every run: {out}")


if __name__ == "__main__":
    main()

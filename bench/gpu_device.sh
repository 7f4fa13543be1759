#!/usr/bin/env bash
# The GPU engine's figures on a machine with a GPU (issue 21), in one go:
# the adapters the machine offers, `beamform bench` on the CPU and on the
# GPU side by side, and `ulm reconstruct` frames/s on each, on a recording
# of the paper's AM sequence made there. Everything lands in OUT:
# gpu.txt (nvidia-smi, Vulkan drivers), cpu.txt (lscpu), bench-cpu.json,
# bench-gpu.json, ulm-cpu.json, ulm-gpu.json and summary.json (the figures
# the issue asks for, with the adapter that ran them).
#
# BIN holds the release binaries (beamform, ulm, supervisor and the stages
# it starts); to carry them to a machine without a toolchain, strip copies:
#   cargo build --release && mkdir -p target/device-bin &&
#   for b in beamform ulm supervisor acquire register robot robot-sim console; do
#     strip -o target/device-bin/$b target/release/$b; done
# Usage: bench/gpu_device.sh [BIN] [OUT]   (FRAMES, default 200: reconstructed frames)
set -uo pipefail
cd "$(dirname "$0")/.."
bin=${1:-target/release}
out=${2:-${TMPDIR:-/tmp}/tandem-gpu-device}
frames=${FRAMES:-200}
mkdir -p "$out"
{
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv || echo "no nvidia-smi"
  echo "Vulkan drivers:"; ls /usr/share/vulkan/icd.d /etc/vulkan/icd.d 2>&1
  vulkaninfo --summary 2>&1 | head -40 || true
} > "$out/gpu.txt" 2>&1
lscpu > "$out/cpu.txt" 2>&1
"$bin/beamform" bench --device cpu > "$out/bench-cpu.json" 2> "$out/bench-cpu.err"
"$bin/beamform" bench --device gpu > "$out/bench-gpu.json" 2> "$out/bench-gpu.err" || echo "the GPU bench failed: $out/bench-gpu.err" >&2
rm -rf "$out/run"
"$bin/supervisor" start pipelines/demo.toml --out "$out/run" --quiet \
  --set run.duration_s=$(python3 -c "print(max(2.5, $frames / 85 + 0.5))") --set sequence.kind=am \
  --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 --set run.seed=5 > /dev/null 2> "$out/run.err"
for device in cpu gpu; do
  rm -rf "$out/ulm-$device"
  "$bin/ulm" reconstruct "$out/run" --region=-4:4,-4:4,26.2:27.8 --frames 0..$frames --localiser gaussian --device $device \
    --out "$out/ulm-$device" > "$out/ulm-$device.json" 2> "$out/ulm-$device.err" || echo "ulm reconstruct --device $device failed: $out/ulm-$device.err" >&2
done
rm -f "$out/run/rf.bin"
python3 - "$out" <<'EOF'
import json, sys, os
out = sys.argv[1]
def load(name):
    try:
        return json.load(open(os.path.join(out, name)))
    except Exception as e:
        return {"error": str(e)}
cpu, gpu = load("bench-cpu.json"), load("bench-gpu.json")
cases = {}
for k, g in gpu.items():
    c = cpu.get(k)
    if isinstance(g, dict) and "median_ms" in g and isinstance(c, dict):
        cases[k] = {"dims": g["dims"], "elements": g["elements"], "cpu_kernel": c["kernel"], "cpu_ms": c["median_ms"],
                    "gpu_ms": g["median_ms"], "upload_ms": g.get("upload_ms"), "kernel_ms": g.get("kernel_ms"),
                    "readback_ms": g.get("readback_ms"), "gpu_voxel_channels_per_s": g["voxel_channels_per_s"],
                    "cpu_voxel_channels_per_s": c["voxel_channels_per_s"], "gpu_over_cpu_speed": c["median_ms"] / g["median_ms"],
                    "worst_difference_from_cpu_of_peak": g.get("worst_difference_from_cpu_of_peak"), "adapter": g.get("adapter")}
ulm = {d: load(f"ulm-{d}.json").get("report", {}).get("processed", {}).get("frames_per_s") for d in ["cpu", "gpu"]}
summary = {"cases": cases, "ulm_reconstruct_frames_per_s": ulm, "cpu_threads": cpu.get("threads")}
json.dump(summary, open(os.path.join(out, "summary.json"), "w"), indent=1)
print(json.dumps(summary))
EOF

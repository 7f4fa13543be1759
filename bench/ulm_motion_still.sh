#!/usr/bin/env bash
# What the motion correction's defaults are for: its error on a still
# phantom (the first 40 frames of an AM recording, before the stage moves),
# where every displacement it reports is error. Measured on the contrast
# slab itself (weak hydrogel, bubbles flowing through) with and without
# clipping and smoothing, and on the default cube around the landmark.
# Prints one JSON line per case: the largest reported displacement and
# the RMS error against the truth. Needs the release build and about 3
# minutes on two cores. Usage: bench/ulm_motion_still.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-still}
mkdir -p "$out"
rm -rf "$out/run"
target/release/supervisor start pipelines/demo.toml --out "$out/run" --quiet --set run.duration_s=1.5 --set sequence.kind=am \
  --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 --set run.time_scale=1.5 --set run.seed=5 --set phantom.bubbles_per_ml=1e4 > /dev/null
summary='import json,sys; r=json.load(sys.stdin)["report"]; print(json.dumps({"case": sys.argv[1], "motion_max_abs_mm": r["motion_max_abs_mm"], "motion_error_rms_um": r["motion_error_rms_um"], "motion_confidence_median": r["motion_confidence_median"], "frames_untrusted": len(r["frames_untrusted_motion"]), "frames": r["frames_evaluated"]}))'
slab=-4.5:4.5,-4.5:4.5,25.7:28.3
run_case() {
  local name=$1; shift
  rm -rf "$out/$name"
  target/release/ulm reconstruct "$out/run" --region=-4:4,-4:4,26.2:27.8 --frames 0..40 --threads 2 --localiser gaussian --chunk-frames 40 --bmode-every 40 --out "$out/$name" "$@" \
    | python3 -c "$summary" "$name"
}
run_case slab-raw --motion-region=$slab --motion-clip-quantile 1 --motion-smooth-fwhm-mm 0
run_case slab-clipped --motion-region=$slab --motion-clip-quantile 0.6 --motion-smooth-fwhm-mm 0
run_case slab-clipped-smoothed --motion-region=$slab --motion-clip-quantile 0.6 --motion-smooth-fwhm-mm 0.4
run_case landmark-unsmoothed --motion-smooth-fwhm-mm 0
run_case landmark-default

#!/usr/bin/env bash
# Motion correction and throughput of `ulm reconstruct`.
#
# A 3 s recording of the paper's AM sequence with tracking off while the
# stage moves the phantom at 3 mm/s along (1, 0.3, 0.5) (the landmark goes
# about 6 mm), and one with tracking on (the default motion). Each is
# reconstructed on every 6th frame with one job and with two; prints one
# JSON line per case: the motion's RMS error against the landmark's true
# displacement, the localisation scores, tracks, and frames per second.
# Needs the release build and about 8 minutes on two cores.
# Usage: bench/ulm_motion.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-motion}
mkdir -p "$out"
region=-4:4,-4:4,26.2:27.8
common=(--set run.duration_s=3 --set sequence.kind=am --set sequence.receive_start_mm=19 --set sequence.depth_mm=31
        --set run.time_scale=1.5 --set run.seed=5 --set phantom.bubbles_per_ml=1e4)
# The worst motion error at the chunks' cold starts and anywhere, from motion.csv (um).
summary='import csv,json,sys; r=json.load(sys.stdin)["report"]; p=r["processed"]
rows=[x for x in csv.DictReader(open(sys.argv[3] + "/motion.csv")) if x["truth_dx_mm"] != "NaN"]
err=lambda x: max(abs(float(x[d + "_mm"]) - float(x["truth_" + d + "_mm"])) for d in ["dx","dy","dz"]) * 1e3
print(json.dumps({"case": sys.argv[1], **{k: r[k] for k in ["frames_evaluated","motion_max_abs_mm","motion_error_rms_um","motion_confidence_median","frames_untrusted_motion","localisations","rmse_um","jaccard","tracks_kept"]}, "tracked": {k: (r["tracked"] or {}).get(k) for k in ["rmse_um","rmse_axes_um","jaccard"]}, "motion_worst_error_um": max(map(err, rows)), "motion_worst_cold_start_error_um": max(err(x) for x in rows if x["cold_start"] == "true"), "jobs": sys.argv[2], "frames_per_s": p["frames_per_s"]}))'
rm -rf "$out/off" "$out/on"
target/release/supervisor start pipelines/demo.toml --out "$out/off" --quiet "${common[@]}" --set tracking.enabled=false \
  --set motion.profile=constant --set "motion.direction=[1.0, 0.3, 0.5]" --set motion.range_mm=8 --set motion.speed_mm_s=3 --set motion.start_delay_s=0.3 > /dev/null
target/release/supervisor start pipelines/demo.toml --out "$out/on" --quiet "${common[@]}" > /dev/null
for run in off on; do
  for jobs in 1 2; do
    rm -rf "$out/$run/ulm-$jobs"
    target/release/ulm reconstruct "$out/$run" --region=$region --every 6 --threads 2 --jobs $jobs --chunk-frames 16 --localiser gaussian --out "$out/$run/ulm-$jobs" \
      | python3 -c "$summary" "tracking $run" "$jobs" "$out/$run/ulm-$jobs"
  done
done
target/release/ulm compare "$out/on/ulm-1" "$out/off/ulm-1" --out "$out/compare" > /dev/null
echo "{\"compare\": \"$out/compare\"}"

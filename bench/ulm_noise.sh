#!/usr/bin/env bash
# Localisation scores against channel noise, and one reconstruction.
#
# For each channel noise level: a 4 s recording of the paper's AM sequence
# (narrow receive window, tracking on, 1e4 bubbles per mL), then
# `ulm localise` with both localisers on every 4th frame; at the default
# level also `ulm reconstruct` on every frame (tracks, maps, FSC). Prints
# one JSON line per case. Needs the release build (`cargo build --release`)
# and about 10 minutes on two cores. Usage: bench/ulm_noise.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-noise}
mkdir -p "$out"
region=-4:4,-4:4,26.2:27.8
summary='import json,sys; d=json.load(sys.stdin)
if "localise" in d: v=d["localise"]; print(json.dumps({"case": sys.argv[1], **{f: v[f] for f in ["frames_evaluated","localisations","rmse_mm","rmse_axes_mm","precision","recall","jaccard","frames_per_s"]}}))
else: r=d["report"]; print(json.dumps({"case": sys.argv[1], **{f: r[f] for f in ["frames_evaluated","localisations","rmse_um","rmse_axes_um","precision","recall","jaccard","tracks_kept","tracks_following_one_bubble","fsc_resolution_um","motion_error_rms_um"]}, "frames_per_s": r["processed"]["frames_per_s"]}))'
for db in -20 -30 -40 -50; do
  run="$out/noise$db"
  rm -rf "$run"
  target/release/supervisor start pipelines/demo.toml --out "$run" --quiet \
    --set run.duration_s=4 --set sequence.kind=am --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 \
    --set run.time_scale=1.5 --set run.seed=11 --set phantom.bubbles_per_ml=1e4 --set scanner.channel_noise_db=$db > /dev/null
  for loc in ncc-cubic gaussian; do
    target/release/ulm localise "$run" --region=$region --every 4 --threads 2 --localiser $loc --out "$run/$loc" | python3 -c "$summary" "noise $db dB, $loc"
  done
  if [ "$db" = -30 ]; then
    target/release/ulm reconstruct "$run" --region=$region --threads 2 --localiser gaussian --out "$run/reconstruct" | python3 -c "$summary" "noise $db dB, reconstruct"
  fi
  rm -f "$run/rf.bin"
done

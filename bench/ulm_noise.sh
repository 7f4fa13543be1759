#!/usr/bin/env bash
# Localisation scores against channel noise: single frames and tracks.
#
# For each phantom seed (SEEDS, default "11 5": where the bubbles flow
# differs, and with it how many pass closer than the PSF to another) and
# channel noise level: a 3 s recording of the paper's AM sequence (narrow
# receive window, tracking on, 1e4 bubbles per mL), then `ulm localise`
# with both localisers on every 8th frame (each frame on its own), and
# `ulm reconstruct` on every 2nd frame (tracks, motion correction; its
# `tracked` figures score the smoothed tracks the maps are made of).
# Prints one JSON line per case. Needs the release build (`cargo build
# --release`) and about 15 minutes on two cores.
# Usage: bench/ulm_noise.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-noise}
mkdir -p "$out"
region=-4:4,-4:4,26.2:27.8
summary='import json,sys; d=json.load(sys.stdin)
fig=lambda v: {f: v.get(f) for f in ["rmse_um","rmse_axes_um","precision","recall","jaccard"]}
if "localise" in d: v=d["localise"]; print(json.dumps({"case": sys.argv[1], "frames": v["frames_evaluated"], "localisations": v["localisations"], **fig(v), "frames_per_s": v["frames_per_s"]}))
else: r=d["report"]; print(json.dumps({"case": sys.argv[1], "frames": r["frames_evaluated"], "localisations": r["localisations"], **fig(r), "tracked": fig(r["tracked"] or {}), "tracks_kept": r["tracks_kept"], "motion_error_rms_um": r["motion_error_rms_um"], "frames_per_s": r["processed"]["frames_per_s"]}))'
for seed in ${SEEDS:-11 5}; do
for db in -20 -30 -40 -50; do
  run="$out/seed$seed/noise$db"
  rm -rf "$run"
  target/release/supervisor start pipelines/demo.toml --out "$run" --quiet \
    --set run.duration_s=3 --set sequence.kind=am --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 \
    --set run.time_scale=1.5 --set run.seed=$seed --set phantom.bubbles_per_ml=1e4 --set scanner.channel_noise_db=$db > /dev/null
  for loc in ncc-cubic gaussian; do
    target/release/ulm localise "$run" --region=$region --every 8 --threads 2 --localiser $loc --out "$run/$loc" | python3 -c "$summary" "seed $seed, noise $db dB, $loc, single frames"
  done
  target/release/ulm reconstruct "$run" --region=$region --every 2 --threads 2 --localiser gaussian --chunk-frames 32 --out "$run/reconstruct" \
    | python3 -c "$summary" "seed $seed, noise $db dB, gaussian, reconstruct"
  rm -f "$run/rf.bin"
done
done

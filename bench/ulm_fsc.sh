#!/usr/bin/env bash
# The resolution of the density map by FSC, on the default phantom.
#
# A recording of the paper's AM sequence (narrow receive window, tracking
# on, the default crossed channels at BUBBLES_PER_ML, default the
# phantom's 5e4 per mL) of DURATION_S seconds (default 20), reconstructed
# on every 2nd frame; prints
# the report's figures as one JSON line: FSC resolution (even against odd
# tracks, half-bit threshold) beside the true bubbles' own tracks' FSC on
# the same frames (what perfect localisation would give), tracks,
# single-frame and tracked scores, frames per second. Needs the release
# build and, for 20 s, about 15 minutes on two cores and 6 GB of disk;
# the recording's rf.bin is deleted after unless KEEP_RF is set.
# Usage: bench/ulm_fsc.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-fsc}
mkdir -p "$out"
rm -rf "$out/run" "$out/ulm"
target/release/supervisor start pipelines/demo.toml --out "$out/run" --quiet \
  --set run.duration_s=${DURATION_S:-20} --set sequence.kind=am --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 \
  --set run.time_scale=1.5 --set run.seed=5 ${BUBBLES_PER_ML:+--set phantom.bubbles_per_ml=$BUBBLES_PER_ML} > /dev/null
target/release/ulm reconstruct "$out/run" --region=-4:4,-4:4,26.2:27.8 --every 2 --threads 2 --localiser gaussian --out "$out/ulm" \
  | python3 -c 'import json,sys; r=json.load(sys.stdin)["report"]
fig=lambda v: {f: (v or {}).get(f) for f in ["rmse_um","rmse_axes_um","precision","recall","jaccard"]}
print(json.dumps({"frames": r["frames_evaluated"], "localisations": r["localisations"], "tracks_kept": r["tracks_kept"], "tracks_following_one_bubble": r["tracks_following_one_bubble"], "track_points_on_main_bubble": r["track_points_on_main_bubble"], "fsc_resolution_um": r["fsc_resolution_um"], "fsc_resolution": r["fsc_resolution"], "fsc_last_crossing_um": r["fsc_last_crossing_um"], "fsc_nyquist_um": r["fsc_nyquist_um"], "true_tracks": r["true_tracks"], "fsc_true_tracks_resolution_um": r["fsc_true_tracks_resolution_um"], "single_frames": fig(r), "tracked": fig(r["tracked"]), "tracked_isolated": fig(r["tracked_isolated"]), "tracked_crowded": fig(r["tracked_crowded"]), "motion_error_rms_um": r["motion_error_rms_um"], "frames_per_s": r["processed"]["frames_per_s"]}))'
[ -n "${KEEP_RF:-}" ] || rm -f "$out/run/rf.bin"

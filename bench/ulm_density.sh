#!/usr/bin/env bash
# Localisation scores against the bubbles' concentration, isolated and
# crowded bubbles apart.
#
# A true bubble is crowded when another lies within 1.5 FWHM of the PSF
# along each axis (report.json `crowding_mm`, the ellipsoid's semi-axes:
# about 0.6 mm laterally, 0.2 mm in depth here): its peak in the image
# moves by up to 0.2 mm (bench/ulm_misses.py). How many are crowded grows
# with the concentration; how well the isolated ones are found is most of
# the localiser's own quality.
#
# For each phantom seed (SEEDS, default "11 5") and concentration
# (DENSITIES, bubbles per mL, default "2e3 1e4 5e4"): a 3 s recording of the
# paper's AM sequence at the default -30 dB channel noise (narrow receive
# window, tracking on), then `ulm localise` (Gaussian) on every 8th frame
# and `ulm reconstruct` on every 2nd (tracks, motion correction). Prints
# one JSON line per case. Needs the release build (`cargo build --release`)
# and about 12 minutes on two cores.
# Usage: bench/ulm_density.sh [scratch dir]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-${TMPDIR:-/tmp}/tandem-ulm-density}
mkdir -p "$out"
region=-4:4,-4:4,26.2:27.8
summary='import json,sys
fig=lambda v: v and {"truth": v["score"]["tp"] + v["score"]["fn"], **{f: v.get(f) for f in ["rmse_um","precision","recall","jaccard"]}}
def split(v, pre):
    s = {c: fig(v[pre + "_" + c if pre else c]) for c in ["isolated", "crowded"]}
    whole = fig(v[pre] if pre else v)
    return {"all": whole, **s, "crowded_share": (s["crowded"] or {"truth": 0})["truth"] / max(whole["truth"], 1)}
d=json.load(sys.stdin)
if "localise" in d: v=d["localise"]; print(json.dumps({"case": sys.argv[1], "frames": v["frames_evaluated"], "crowding_mm": v["crowding_mm"], **split(v, "")}))
else: r=d["report"]; print(json.dumps({"case": sys.argv[1], "frames": r["frames_evaluated"], "crowding_mm": r["crowding_mm"], "tracked": split(r, "tracked"), "tracks_following_one_bubble": r["tracks_following_one_bubble"], "frames_per_s": r["processed"]["frames_per_s"]}))'
for seed in ${SEEDS:-11 5}; do
for density in ${DENSITIES:-2e3 1e4 5e4}; do
  run="$out/seed$seed/density$density"
  rm -rf "$run"
  target/release/supervisor start pipelines/demo.toml --out "$run" --quiet \
    --set run.duration_s=3 --set sequence.kind=am --set sequence.receive_start_mm=19 --set sequence.depth_mm=31 \
    --set run.time_scale=1.5 --set run.seed=$seed --set phantom.bubbles_per_ml=$density > /dev/null
  target/release/ulm localise "$run" --region=$region --every 8 --threads 2 --localiser gaussian --out "$run/localise" \
    | python3 -c "$summary" "seed $seed, $density per mL, single frames"
  target/release/ulm reconstruct "$run" --region=$region --every 2 --threads 2 --localiser gaussian --chunk-frames 32 --out "$run/reconstruct" \
    | python3 -c "$summary" "seed $seed, $density per mL, tracked"
  rm -f "$run/rf.bin"
done
done

#!/usr/bin/env bash
# The FSC that perfect localisation and tracking would reach, against the
# recording's length and the bubbles' concentration.
#
# `ulm true-fsc` draws the true bubbles' own tracks straight from the
# phantom of pipelines/demo.toml (the default crossed channels), seen on
# every 2nd frame at the volume rate, in the region `bench/ulm_fsc.sh`
# reconstructs, exactly as `ulm reconstruct` draws its tracks, and gives
# the FSC between the even and the odd ones. No beamforming: what a
# recording of that length and concentration could show at best. Prints
# one JSON line per case: seeds (SEEDS, default "1 2 3"), concentrations
# (DENSITIES, per mL, default "1e4 5e4 2e5 1e6 5e6") and lengths
# (DURATIONS_S, default "20 70 200"). Needs the release build; about 10
# minutes on two cores. Usage: bench/ulm_true_fsc.sh
set -euo pipefail
cd "$(dirname "$0")/.."
for seed in ${SEEDS:-1 2 3}; do
  for c in ${DENSITIES:-1e4 5e4 2e5 1e6 5e6}; do
    for d in ${DURATIONS_S:-20 70 200}; do
      target/release/ulm true-fsc pipelines/demo.toml --region=-4:4,-4:4,26.2:27.8 --every 2 \
        --seed "$seed" --bubbles-per-ml "$c" --duration-s "$d" \
        | python3 -c 'import json,sys; r=json.load(sys.stdin); r.pop("fsc"); r.pop("pipeline"); print(json.dumps(r))'
    done
  done
done

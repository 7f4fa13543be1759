#!/usr/bin/env python3
"""Two `ulm reconstruct` outputs of the same recording and chunks, side by side
(a regression check between builds): the report's scores, the maps' largest
difference (share of the peak) and correlation, and each run's frames/s and
timings. Needs numpy and nibabel (the tests' peers venv has both).

Usage: target/peers-venv/bin/python bench/compare_ulm.py BEFORE_OUT AFTER_OUT
"""
import json
import sys

import nibabel as nb
import numpy as np

before, after = sys.argv[1], sys.argv[2]
ra, rb = (json.load(open(d + "/report.json")) for d in (before, after))
rows = {}
for k in ["localisations", "rmse_um", "jaccard", "precision", "recall", "tracks_kept", "fsc_resolution_um",
          "fsc_true_tracks_resolution_um", "motion_error_rms_um"]:
    rows[k] = [ra.get(k), rb.get(k)]
for k in ["rmse_um", "jaccard"]:
    rows["tracked " + k] = [ra["tracked"].get(k), rb["tracked"].get(k)]
maps = {}
for f in ["density.nii.gz", "power-doppler.nii.gz", "mean-bmode.nii.gz"]:
    x, y = (np.asarray(nb.load(d + "/" + f).dataobj, dtype=np.float64) for d in (before, after))
    maps[f] = {"worst_difference_of_peak": float(np.abs(x - y).max() / max(np.abs(x).max(), 1e-30)),
               "correlation": float(np.corrcoef(x.ravel(), y.ravel())[0, 1])}
speed = {name: {"frames_per_s": r["processed"]["frames_per_s"], "timings_ms_per_frame": r["processed"].get("timings_ms_per_frame")}
         for name, r in (("before", ra), ("after", rb))}
print(json.dumps({"scores": rows, "maps": maps, "speed": speed}, indent=1))

#!/usr/bin/env python3
"""Can crowded bubbles be placed by fitting points to the complex image?

Usage: bench/ulm_pairs.py <run folder> <ulm reconstruct out> [frames]

The contrast image is the magnitude of the echoes' coherent sum, so two
bubbles closer than the PSF interfere: one peak between them, or two
pushed apart (docs/BENCHMARKS.md, "what a neighbour does"). In the complex
delay-and-sum (`beamform volume --complex`) the echoes add linearly, and a
sum of point images can be fitted to it. This script measures whether
that works on a recording, against the simulator's truth:

1. The PSF model, from isolated true bubbles (no other within 1.2 mm): a
   Gaussian envelope with a linear phase, c exp(-|(x - p) / s|^2 / 2)
   exp(i k.(x - p)), every parameter fitted per bubble; the medians of s
   are the model's envelope, and its phase slope k a linear function of
   the position fitted to the bubbles' (the slope turns with the lateral
   position: the aperture is seen from another side; PHASE=constant
   takes the median slope instead, for comparison). Reported: how far the
   free fit places a bubble from the truth (bias and spread: what the
   noise leaves on a single frame), and the share of each crop's energy
   one point leaves. CALIBRATE=maxima fits the model to the brightest
   isolated maxima instead (no other above a quarter of it within 1.2 mm),
   as a recording without truth would (the free-fit error is then
   against the fit itself, 0).
2. With the model fixed, one point fitted to each isolated bubble (its
   error against the truth, beside `ulm reconstruct`'s nearest
   single-frame localisation) and to each crowded pair (two true bubbles
   within 0.6 mm laterally and 0.2 mm in depth, no third within 1 mm,
   fitted from the brightest voxel of a crop around them); then two
   points (complex amplitudes solved linearly, positions by least
   squares, from the one point and the largest residual; the truth is
   not used in the fits). Reported by the pair's separation: the share of
   the pairs' bubbles with a fitted point within lambda/4, and of pairs
   with both, against `ulm reconstruct`'s localisations in those frames;
   and how much of the energy one and two points leave, for pairs and for
   single bubbles (what a detector would have to tell apart).

Needs the release build (target/release/beamform), numpy and scipy; the
run's rf.bin; `ulm reconstruct`'s chunks for the same frames (its
localisations). Frames: every 8th of those reconstructed, at most
[frames] (default 40). Prints one JSON object.
"""
import glob, json, math, os, sys, tempfile

import numpy as np

from complex_fit import Run, fit_free, fit_points, model

run_dir, out = sys.argv[1], sys.argv[2]
max_frames = int(sys.argv[3]) if len(sys.argv) > 3 else 40
run = Run(run_dir, out)
lam = run.wavelength_mm
truth = {f: [p for _, p in bs] for f, bs in run.truth.items()}
found = {}
for path in sorted(glob.glob(f"{out}/chunks/c*.json")):
    for f in json.load(open(path))["frames"]:
        found[f["frame"]] = [np.array(p["probe_mm"]) for p in f["found"]]
frames = sorted(found)[::8][:max_frames]

inside = run.inside
lateral = lambda a, b: math.hypot(a[0] - b[0], a[1] - b[1])
free, singles, pairs = [], [], []
with tempfile.TemporaryDirectory() as tmp:
    vols = {frame: run.complex_volume(frame, tmp) for frame in frames}
    # 1. The model from isolated bubbles.
    isolated = []
    for frame in frames:
        bs = truth.get(frame, [])
        for i, b in enumerate(bs):
            others = [np.linalg.norm(b - o) for j, o in enumerate(bs) if j != i]
            if inside(b) and (not others or min(others) > 1.2):
                c = run.crop(vols[frame], b, np.array([4, 4, 3]))
                if c is not None:
                    isolated.append((frame, b, c))
    if os.environ.get("CALIBRATE", "truth") == "maxima":
        # As a real recording allows: the brightest isolated maxima, no
        # truth (their fitted place stands in for it).
        for frame in frames:
            for p in run.isolated_maxima(vols[frame]):
                c = run.crop(vols[frame], p, np.array([4, 4, 3]))
                if c is not None:
                    x, left = fit_free(*c, p)
                    if left < 0.3:
                        free.append((x, left, x[:3]))
    else:
        for frame, b, (patch, grid) in isolated:
            x, left = fit_free(patch, grid, b)
            free.append((x, left, b))
    s, k, ks, slope_r2 = model(free, os.environ.get("PHASE", "position"))
    # 2. Fixed model: isolated bubbles and crowded pairs.
    def nearest(frame, p):
        fs = found.get(frame, [])
        return min((np.linalg.norm(f - p) for f in fs), default=math.inf)
    for frame, b, (patch, grid) in isolated:
        (p,), _, left1, res = fit_points(patch, grid, [b], s, k)
        at = np.unravel_index(np.argmax(np.abs(res)), res.shape)
        ps, _, left2, _ = fit_points(patch, grid, [p, grid[at]], s, k)
        singles.append(dict(error_um=1e3 * np.linalg.norm(p - b), ulm_um=1e3 * nearest(frame, b), left1=left1, left2=left2))
    for frame in frames:
        bs = truth.get(frame, [])
        for i in range(len(bs)):
            for j in range(i + 1, len(bs)):
                a, b = bs[i], bs[j]
                if not (inside(a) and inside(b) and lateral(a, b) < 0.6 and abs(a[2] - b[2]) < 0.2):
                    continue
                mid = 0.5 * (a + b)
                if any(np.linalg.norm(o - mid) < 1.0 for m, o in enumerate(bs) if m not in (i, j)):
                    continue
                c = run.crop(vols[frame], mid, np.array([6, 6, 3]))
                if c is None:
                    continue
                patch, grid = c
                peak = grid[np.unravel_index(np.argmax(np.abs(patch)), patch.shape)]
                (p,), _, left1, res = fit_points(patch, grid, [peak], s, k)
                at = np.unravel_index(np.argmax(np.abs(res)), res.shape)
                ps, amp, left2, _ = fit_points(patch, grid, [p, grid[at]], s, k)
                e = min(max(np.linalg.norm(ps[0] - a), np.linalg.norm(ps[1] - b)), max(np.linalg.norm(ps[0] - b), np.linalg.norm(ps[1] - a)))
                each = [min(np.linalg.norm(q - t) for q in ps) <= lam / 4 for t in (a, b)]
                ulm_each = [nearest(frame, t) <= lam / 4 for t in (a, b)]
                pairs.append(dict(separation_mm=float(np.linalg.norm(a - b)), both_error_um=1e3 * e, each=each, ulm_each=ulm_each, ulm_both=bool(max(nearest(frame, a), nearest(frame, b)) <= lam / 4),
                                  ulm_one=bool(min(nearest(frame, a), nearest(frame, b)) <= lam / 4), left1=left1, left2=left2))

q = lambda v, f: float(np.percentile(v, f)) if len(v) else None
med = lambda v: q(v, 50)
within = lambda v: float(np.mean(np.array(v) <= 1e3 * lam / 4)) if len(v) else None
by_sep = {}
for lo, hi in [(0, 0.2), (0.2, 0.4), (0.4, 0.8)]:
    sel = [p for p in pairs if lo <= p["separation_mm"] < hi]
    by_sep[f"{lo}-{hi} mm"] = dict(pairs=len(sel), two_point_both_within_lambda_4=within([p["both_error_um"] for p in sel]),
                                  two_point_each_within=float(np.mean([e for p in sel for e in p["each"]])) if sel else None,
                                  ulm_each_within=float(np.mean([e for p in sel for e in p["ulm_each"]])) if sel else None,
                                  ulm_both_within=float(np.mean([p["ulm_both"] for p in sel])) if sel else None,
                                  ulm_one_within=float(np.mean([p["ulm_one"] for p in sel])) if sel else None,
                                  energy_left_1_point_median=med([p["left1"] for p in sel]), energy_left_2_points_median=med([p["left2"] for p in sel]))
print(json.dumps(dict(
    frames=len(frames), wavelength_mm=lam,
    model=dict(isolated_bubbles=len(free), envelope_sigma_mm=s.tolist(), phase_slope_rad_per_mm=np.median(ks, 0).tolist(), phase_model=os.environ.get("PHASE", "position"), calibrated_on=os.environ.get("CALIBRATE", "truth"),
               free_fit_energy_left=dict(median=med([l for _, l, _ in free]), p90=q([l for _, l, _ in free], 90)),
               free_fit_error_um=dict(median=med([1e3 * np.linalg.norm(x[:3] - b) for x, _, b in free]), within_lambda_4=within([1e3 * np.linalg.norm(x[:3] - b) for x, _, b in free])),
               free_fit_bias_um=(1e3 * np.mean([x[:3] - b for x, _, b in free], 0)).tolist(),
               free_fit_spread_um=(1e3 * np.std([x[:3] - b for x, _, b in free], 0)).tolist(),
               phase_slope_spread_rad_per_mm=np.std(ks, 0).tolist(), phase_slope_on_position_r2=slope_r2),
    singles=dict(n=len(singles), one_point_error_um=dict(median=med([x["error_um"] for x in singles]), within_lambda_4=within([x["error_um"] for x in singles])),
                 ulm_nearest_um=dict(median=med([x["ulm_um"] for x in singles]), within_lambda_4=within([x["ulm_um"] for x in singles])),
                 energy_left_1_point=dict(median=med([x["left1"] for x in singles]), p90=q([x["left1"] for x in singles], 90)),
                 energy_left_2_points=dict(median=med([x["left2"] for x in singles]), p10=q([x["left2"] for x in singles], 10))),
    pairs=by_sep), indent=1))

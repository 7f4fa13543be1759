#!/usr/bin/env python3
"""What the two-point fit of bench/ulm_pairs.py would give the tracks.

Usage: bench/ulm_pairs_tracked.py <run folder> <ulm reconstruct out> <new out> -- <the reconstruct's options>

Copies the reconstruct output's chunks to <new out>, and in each frame
refits every localisation in the complex image (`beamform volume
--complex`, probe frame), in a crop of 13 x 13 x 7 voxels around it,
together with everything else that shines in that crop: the frame's
other localisations there and the crop's maxima above a quarter of the
centre's magnitude that no localisation accounts for (within 0.3 mm).
Fitting the neighbours too is what keeps a bubble with a neighbour from
passing for a pair. The test for a second point is the share of the
energy the fit leaves in the bubble's own window (9 x 9 x 5 voxels, the
PSF's main lobe): above what 9 in 10 single bubbles leave (the 90th
percentile over isolated maxima, fitted the same way: no truth), one
more point is fitted there, from the window's largest residual. It is
kept where its amplitude is at least a quarter of the bubble's, it lies
0.1 mm or more from it and more than lambda/2 from every other
localisation. A bubble fitted as two takes its fitted place; with
REFIT=all every localisation does (the complex fit in place of the
magnitude's); a fit that moved one more than lambda keeps its own. Then `ulm
reconstruct` on <new out> with the same options reuses the edited
chunks and redoes the tracks, maps and scores. Prints the tracked
figures of both as one JSON object. (The single-frame scores of <new
out> are the chunks' own, those of the magnitude localiser.)

Needs the release build, numpy and scipy, and the run's rf.bin; about 1 s
a frame on two cores.
"""
import glob, json, os, shutil, subprocess, sys, tempfile

import numpy as np

from complex_fit import ROOT, Run, fit_free, fit_points, model, peaks

if len(sys.argv) < 5 or sys.argv[4] != "--":
    sys.exit(__doc__)
# REFIT=all: every localisation takes its fitted place; pairs (default):
# only those fitted as two, the others keep the magnitude's.
REFIT = os.environ.get("REFIT", "pairs")
if REFIT not in ("pairs", "all"):
    sys.exit(f"REFIT={REFIT}: expected pairs (the default) or all")
run_dir, out, new = sys.argv[1:4]
options = sys.argv[5:]
run = Run(run_dir, out)
lam = run.wavelength_mm
HALF = np.array([6, 6, 3])
# The bubble's own window inside the crop: the PSF's main lobe.
WINDOW = tuple(slice(HALF[a] - w, HALF[a] + w + 1) for a, w in enumerate([4, 4, 2]))
# A maximum this close to a point (lateral, axial) is that point's.
ACCOUNTED_MM = np.array([0.3, 0.3, 0.15])
if os.path.exists(new):
    shutil.rmtree(new)
shutil.copytree(f"{out}/chunks", f"{new}/chunks")
paths = sorted(glob.glob(f"{new}/chunks/c*.json"))
records = [(p, json.load(open(p))) for p in paths]
frames = [f["frame"] for _, c in records for f in c["frames"]]


def neighbours(crop, centre, others):
    """What else shines in the crop: the other localisations inside it,
    then its maxima above a quarter of the centre's magnitude that none
    of these (nor the centre) accounts for."""
    patch, grid = crop
    lo, hi = grid[0, 0, 0], grid[-1, -1, -1]
    pts = [o for o in others if np.all(o >= lo) and np.all(o <= hi)]
    level = 0.25 * abs(patch[tuple(HALF)])
    m = np.abs(patch)
    for q in grid[peaks(m) & (m > level)]:
        if not any(np.all(np.abs(q - o) < ACCOUNTED_MM) for o in [centre] + pts):
            pts.append(q)
    return pts


def window_left(patch, res):
    return float(np.sum(np.abs(res[WINDOW]) ** 2) / np.sum(np.abs(patch[WINDOW]) ** 2))


with tempfile.TemporaryDirectory() as tmp:
    # The model, from isolated maxima of every 8th frame (at most 100).
    free, volumes = [], {}
    for frame in frames[::8][:100]:
        v = volumes[frame] = run.complex_volume(frame, tmp)
        for p in run.isolated_maxima(v):
            c = run.crop(v, p, np.array([4, 4, 3]))
            if c is not None:
                x, left = fit_free(*c, p)
                if left < 0.3:
                    free.append((x, left, x[:3], frame))
    s, k, _, _ = model([f[:3] for f in free])
    # The test's level: what the same fit leaves of a single bubble.
    single = []
    for x, _, _, frame in free:
        c = run.crop(volumes[frame], x[:3], HALF)
        if c is not None:
            pts = [x[:3]] + neighbours(c, x[:3], [])
            single.append(window_left(c[0], fit_points(*c, pts, s, k)[3]))
    threshold = float(np.percentile(single, 90))
    added = moved = kept_own = 0
    neighbours_fitted = []
    for path, chunk in records:
        for f in chunk["frames"]:
            if not f["found"]:
                continue
            v = volumes.get(f["frame"])
            if v is None:
                v = run.complex_volume(f["frame"], tmp)
            d = np.array(f["motion"]["displacement_mm"])
            truth = run.truth.get(f["frame"], [])
            def label(p):
                near = [(np.linalg.norm(b - p), i) for i, b in truth]
                near = [n for n in near if n[0] <= lam / 2]
                return min(near)[1] if near else None
            def place(target, q):
                target["probe_mm"] = q.tolist()
                target["reference_mm"] = (q - d).tolist()
                target["truth_id"] = label(q)
            found = f["found"]
            # Every fit starts from the magnitude's places, not from one
            # another's refits: the order of the frame's list decides nothing.
            start = [np.array(loc["probe_mm"]) for loc in found]
            fitted, extra = [], []
            for n, p in enumerate(start):
                c = run.crop(v, p, HALF)
                if c is None:
                    fitted.append(p)
                    continue
                rest = start[:n] + start[n + 1:]
                pts = [p] + neighbours(c, p, rest)
                neighbours_fitted.append(len(pts) - 1)
                ps, amp, _, res = fit_points(*c, pts, s, k)
                here = ps[0] if REFIT == "all" else p
                if window_left(c[0], res) > threshold:
                    w = np.abs(res[WINDOW])
                    at = tuple(np.array(np.unravel_index(np.argmax(w), w.shape)) + [sl.start for sl in WINDOW])
                    ps2, amp2, _, _ = fit_points(*c, [ps[0], c[1][at]] + list(ps[1:]), s, k)
                    q = ps2[1]
                    if abs(amp2[1]) >= 0.25 * abs(amp2[0]) and np.linalg.norm(ps2[0] - q) >= 0.1 and not any(np.linalg.norm(q - o) <= lam / 2 for o in rest + extra):
                        here = ps2[0]
                        extra.append(q)
                if np.linalg.norm(here - p) > lam:
                    kept_own += 1
                    here = p
                moved += int(np.linalg.norm(here - p) > 1e-6)
                fitted.append(here)
            for loc, q in zip(found, fitted):
                place(loc, q)
            for q in extra:
                target = dict(found[0])
                place(target, q)
                found.append(target)
            added += len(extra)
        json.dump(chunk, open(path, "w"))

exe = os.path.join(ROOT, "target/release/ulm")
r = subprocess.run([exe, "reconstruct", run_dir, *options, "--out", new], capture_output=True, text=True)
if r.returncode != 0:
    sys.exit(f"ulm reconstruct: {r.stderr}")
after = json.loads(r.stdout)["report"]
before = json.load(open(f"{out}/report.json"))
fig = lambda v: {f: (v or {}).get(f) for f in ["rmse_um", "precision", "recall", "jaccard"]}
both = lambda rep: dict(tracks=rep["tracks_kept"], tracks_following_one_bubble=rep["tracks_following_one_bubble"], track_points_on_main_bubble=rep.get("track_points_on_main_bubble"),
                        fsc_resolution_um=rep["fsc_resolution_um"], tracked=fig(rep["tracked"]), tracked_isolated=fig(rep["tracked_isolated"]), tracked_crowded=fig(rep["tracked_crowded"]))
print(json.dumps(dict(refit=REFIT, model=dict(maxima=len(free), envelope_sigma_mm=s.tolist(), second_point_above_window_energy_left=threshold,
                                 single_window_energy_left_median=float(np.median(single))),
                      neighbours_fitted_per_crop_mean=float(np.mean(neighbours_fitted)) if neighbours_fitted else None,
                      localisations_moved=moved, moved_past_lambda_kept_own=kept_own,
                      localisations_refitted_as_two=added, magnitude=both(before), two_point=both(after)), indent=1))

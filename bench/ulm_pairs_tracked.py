#!/usr/bin/env python3
"""What the two-point fit of bench/ulm_pairs.py would give the tracks.

Usage: bench/ulm_pairs_tracked.py <run folder> <ulm reconstruct out> <new out> -- <the reconstruct's options>

Copies the reconstruct output's chunks to <new out>, and in each frame
refits every localisation in the complex image (`beamform volume
--complex`, probe frame): one point of the model first; where it leaves
more of the energy than 9 in 10 single bubbles do (the 90th percentile
over the isolated maxima the model is calibrated on, no truth), two
points. The second point is kept where its amplitude is at least a
quarter of the first's, it lies 0.1 mm or more from it and more than
lambda/2 from every other localisation of the frame; both then take the
fitted places. Then `ulm reconstruct` on <new out> with the same options
reuses the edited chunks and redoes the tracks, maps and scores. Prints
the tracked figures of both as one JSON object. (The single-frame scores
of <new out> are the chunks' own, those of the magnitude localiser.)

Needs the release build, numpy and scipy, and the run's rf.bin; about 1 s
a frame on two cores.
"""
import glob, json, os, shutil, subprocess, sys, tempfile

import numpy as np

from complex_fit import ROOT, Run, fit_free, fit_points, model

if len(sys.argv) < 5 or sys.argv[4] != "--":
    sys.exit(__doc__)
run_dir, out, new = sys.argv[1:4]
options = sys.argv[5:]
run = Run(run_dir, out)
lam = run.wavelength_mm
if os.path.exists(new):
    shutil.rmtree(new)
shutil.copytree(f"{out}/chunks", f"{new}/chunks")
paths = sorted(glob.glob(f"{new}/chunks/c*.json"))
records = [(p, json.load(open(p))) for p in paths]
frames = [f["frame"] for _, c in records for f in c["frames"]]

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
    crops = [run.crop(volumes[frame], x[:3], np.array([6, 6, 3])) for x, _, _, frame in free]
    single = [fit_points(*c, [x[:3]], s, k)[2] for c, (x, *_) in zip(crops, free) if c is not None]
    threshold = float(np.percentile(single, 90))
    added = 0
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
            found = f["found"]
            extra = []
            for loc in list(found):
                p = np.array(loc["probe_mm"])
                c = run.crop(v, p, np.array([6, 6, 3]))
                if c is None:
                    continue
                (p1,), _, left, res = fit_points(*c, [p], s, k)
                if left <= threshold:
                    continue
                at = np.unravel_index(np.argmax(np.abs(res)), res.shape)
                ps, amp, _, _ = fit_points(*c, [p1, c[1][at]], s, k)
                order = np.argsort(-np.abs(amp))
                ps, amp = ps[order], amp[order]
                others = [np.array(o["probe_mm"]) for o in found + extra if o is not loc]
                if abs(amp[1]) < 0.25 * abs(amp[0]) or np.linalg.norm(ps[0] - ps[1]) < 0.1 or any(np.linalg.norm(ps[1] - o) <= lam / 2 for o in others):
                    continue
                for q, target in [(ps[0], loc), (ps[1], dict(loc))]:
                    target["probe_mm"] = q.tolist()
                    target["reference_mm"] = (q - d).tolist()
                    target["truth_id"] = label(q)
                extra.append(target)
            found.extend(extra)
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
print(json.dumps(dict(model=dict(maxima=len(free), envelope_sigma_mm=s.tolist(), second_point_above_energy_left=threshold),
                      localisations_refitted_as_two=added, magnitude=both(before), two_point=both(after)), indent=1))

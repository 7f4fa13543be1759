#!/usr/bin/env python3
"""What the tracked scores miss, and why: from a `ulm reconstruct` output.

Usage: bench/ulm_misses.py <reconstruct out> <run folder>

Reads tracks.csv, motion.csv, localisations.csv, chunks/run.json and
chunks/psf.json of the output, and the run's truth-bubbles.csv. Prints as
JSON: the true bubbles in the scored zone that no smoothed track point
came within lambda/4 of, split by the distance to their nearest other true
bubble, with the lateral and depth separations of the closest pairs; and
the correlation of a bubble's single-frame localisation errors between
consecutive frames (independent errors are what track smoothing takes off);
and single frames (those with trusted motion) by the distance to the
nearest other true bubble: the share with a localisation within lambda/4
(not PALA's one-to-one pairing), the median distance to the
nearest localisation, and the median shift of that localisation (within
0.25 mm) along the direction away from the neighbour (positive: pushed
away; a neighbour's PSF moves a bubble's peak).
Standard library only.
"""
import csv, json, math, sys
from collections import Counter, defaultdict

out, run = sys.argv[1], sys.argv[2]
ident = json.load(open(f"{out}/chunks/run.json"))
psf = json.load(open(f"{out}/chunks/psf.json"))
g = ident["region"]
lam = ident["wavelength_mm"]
margin = (psf["half"] + 2) * g["spacing_mm"][0]
lo = [g["origin_mm"][a] + margin for a in range(3)]
hi = [g["origin_mm"][a] + (g["dims"][a] - 1) * g["spacing_mm"][a] - margin for a in range(3)]
inside = lambda p: all(lo[a] <= p[a] <= hi[a] for a in range(3))
corrected = ident["motion"] is not None

motion = {int(r["frame"]): [float(r[f"truth_{d}_mm"]) if corrected else 0.0 for d in ("dx", "dy", "dz")] for r in csv.DictReader(open(f"{out}/motion.csv"))}
truth, truth_probe = defaultdict(dict), defaultdict(dict)
for r in csv.DictReader(open(f"{run}/truth-bubbles.csv")):
    f = int(r["frame"])
    if f in motion:
        p = [float(r[k]) for k in ("x_probe_mm", "y_probe_mm", "z_probe_mm")]
        truth_probe[f][int(r["bubble"])] = p
        truth[f][int(r["bubble"])] = [p[a] - motion[f][a] for a in range(3)]
placed = defaultdict(list)
for r in csv.DictReader(open(f"{out}/tracks.csv")):
    placed[int(r["frame"])].append([float(r[k]) for k in ("x_ref_mm", "y_ref_mm", "z_ref_mm")])

found, missed, nearest, pairs = 0, 0, Counter(), Counter()
for f in motion:
    for b, t in truth[f].items():
        if not inside(t):
            continue
        if min((math.dist(t, p) for p in placed[f]), default=math.inf) <= lam / 4:
            found += 1
            continue
        missed += 1
        others = [u for c, u in truth[f].items() if c != b]
        if not others:
            nearest["none"] += 1
            continue
        u = min(others, key=lambda u: math.dist(t, u))
        d = math.dist(t, u)
        nearest["< 0.4 mm" if d < 0.4 else "0.4 mm or more"] += 1
        if d < 0.4:
            pairs[f"lateral {math.hypot(t[0] - u[0], t[1] - u[1]):.1f} mm, depth {abs(t[2] - u[2]):.1f} mm"] += 1

errors = {}
for r in csv.DictReader(open(f"{out}/localisations.csv")):
    if r["truth_bubble"]:
        f, b = int(r["frame"]), int(r["truth_bubble"])
        t = truth_probe[f].get(b)
        if t:
            errors[(f, b)] = [float(r[k]) - t[a] for a, k in enumerate(("x_mm", "y_mm", "z_mm"))]
frames = sorted(motion)
step = {f: n for f, n in zip(frames, frames[1:])}
consecutive = [(e, errors[(step[f], b)]) for (f, b), e in errors.items() if f in step and (step[f], b) in errors]


def corr(xs, ys):
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    sxx, syy = sum((x - mx) ** 2 for x in xs), sum((y - my) ** 2 for y in ys)
    return sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else None


bins = [0.0, 0.2, 0.4, 0.6, 0.8, 1.2, math.inf]
by_neighbour = defaultdict(lambda: {"n": 0, "found": 0, "nearest": [], "away": []})
found_at = defaultdict(list)
for r in csv.DictReader(open(f"{out}/localisations.csv")):
    found_at[int(r["frame"])].append([float(r[k]) for k in ("x_mm", "y_mm", "z_mm")])
trusted = {int(r["frame"]) for r in csv.DictReader(open(f"{out}/motion.csv")) if r["trusted"] == "true"}
for f in motion:
    if f not in trusted:
        continue
    for b, t in truth_probe[f].items():
        if not inside(truth[f][b]):
            continue
        others = [u for c, u in truth_probe[f].items() if c != b]
        u = min(others, key=lambda u: math.dist(t, u), default=None)
        d = math.dist(t, u) if u else math.inf
        k = next(f"{lo_}-{hi_} mm" for lo_, hi_ in zip(bins, bins[1:]) if lo_ <= d < hi_)
        e = by_neighbour[k]
        e["n"] += 1
        near = min(found_at[f], key=lambda p: math.dist(t, p), default=None)
        if near is None:
            continue
        e["found"] += math.dist(t, near) <= lam / 4
        e["nearest"].append(math.dist(t, near))
        if u and math.dist(t, near) <= 0.25:
            away = [(t[a] - u[a]) / d for a in range(3)]
            e["away"].append(sum((near[a] - t[a]) * away[a] for a in range(3)))
median = lambda v: sorted(v)[len(v) // 2] if v else None
um = lambda v: None if v is None else round(1e3 * v)

print(json.dumps({
    "single_frames_by_nearest_other_bubble": {k: {"true_bubbles": e["n"], "a_localisation_within_lambda_4": round(e["found"] / e["n"], 2), "nearest_localisation_median_um": um(median(e["nearest"])), "shift_away_from_neighbour_median_um": um(median(e["away"]))} for k, e in sorted(by_neighbour.items(), key=lambda kv: float(kv[0].split("-")[0]))},
    "true_bubbles_in_zone": found + missed,
    "found_by_tracks": found,
    "missed": missed,
    "missed_by_nearest_other_bubble": dict(nearest),
    "missed_closest_pairs": dict(pairs.most_common(6)),
    "single_frame_error_correlation_xyz": [round(corr([a[k] for a, _ in consecutive], [b[k] for _, b in consecutive]), 2) for k in range(3)] if len(consecutive) > 2 else None,
    "consecutive_pairs": len(consecutive),
}))

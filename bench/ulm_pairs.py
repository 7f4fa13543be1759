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
import csv, glob, json, math, os, subprocess, sys, tempfile
from collections import defaultdict

import numpy as np
from scipy.optimize import least_squares

run, out = sys.argv[1], sys.argv[2]
max_frames = int(sys.argv[3]) if len(sys.argv) > 3 else 40
root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
beamform = os.path.join(root, "target/release/beamform")

seq = json.load(open(f"{run}/sequence.json"))
shape = (len(seq["events"]), seq["n_channels"], seq["n_samples"])
lam = seq["speed_of_sound_m_s"] / seq["probe"]["centre_frequency_hz"] * 1e3
index = {int(r["frame"]): int(r["offset_bytes"]) for r in csv.DictReader(open(f"{run}/rf-index.csv"))}
truth = defaultdict(list)
for r in csv.DictReader(open(f"{run}/truth-bubbles.csv")):
    truth[int(r["frame"])].append(np.array([float(r["x_probe_mm"]), float(r["y_probe_mm"]), float(r["z_probe_mm"])]))
found = {}
for path in sorted(glob.glob(f"{out}/chunks/c*.json")):
    for f in json.load(open(path))["frames"]:
        found[f["frame"]] = [np.array(p["probe_mm"]) for p in f["found"]]
region = json.load(open(f"{out}/chunks/run.json"))["region"]
origin, spacing, dims = (np.array(region[k], float) for k in ("origin_mm", "spacing_mm", "dims"))
dims = dims.astype(int)
far = origin + (dims - 1) * spacing
spec = ",".join(f"{origin[a]:.4f}:{far[a]:.4f}" for a in range(3)) + f"@{spacing[0]}"
frames = sorted(found)[::8][:max_frames]

def complex_volume(frame, tmp):
    rf = np.memmap(f"{run}/rf.bin", dtype=np.int16, mode="r", offset=index[frame], shape=shape)
    np.save(f"{tmp}/rf.npy", np.asarray(rf))
    r = subprocess.run([beamform, "volume", "--rf", f"{tmp}/rf.npy", "--sequence", f"{run}/sequence.json", "--grid", spec, "--contrast", "am",
                        "--beamformer", "das", "--kernel", "avx2", "--envelope-fwhm-mm", "0.2", "--threads", "2", "--complex", "--out", f"{tmp}/iq.npy"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"beamform volume: {r.stderr}")
    v = np.load(f"{tmp}/iq.npy")
    assert tuple(v.shape) == tuple(dims), (v.shape, dims)
    return v

def crop(v, centre, half):
    c = np.round((centre - origin) / spacing).astype(int)
    lo, hi = c - half, c + half + 1
    if np.any(lo < 0) or np.any(hi > dims):
        return None
    sl = tuple(slice(lo[a], hi[a]) for a in range(3))
    grid = np.stack(np.meshgrid(*[origin[a] + spacing[a] * np.arange(lo[a], hi[a]) for a in range(3)], indexing="ij"), -1)
    return v[sl], grid

def point(grid, p, s, k):
    # k: a phase slope, or a (4, 3) map from the position (x, y, z, 1) to one.
    d = grid - p
    if np.ndim(k) == 2:
        k = np.concatenate([p, [1.0]]) @ k
    return np.exp(-0.5 * np.sum((d / s) ** 2, -1) + 1j * np.sum(d * k, -1))

def stack(z):
    return np.concatenate([z.real.ravel(), z.imag.ravel()])

def fit_free(patch, grid, p0):
    """One point, every parameter free: position, envelope, phase slope."""
    def resid(x):
        p, s, k, c = x[:3], np.exp(x[3:6]), x[6:9], x[9] + 1j * x[10]
        return stack(patch - c * point(grid, p, s, k))
    a = patch[tuple(np.array(patch.shape) // 2)]
    x0 = np.concatenate([p0, np.log([0.17, 0.17, 0.09]), [0, 0, 0], [a.real, a.imag]])
    r = least_squares(resid, x0, method="lm")
    return r.x, float(np.sum(r.fun ** 2) / np.sum(np.abs(patch) ** 2))

def fit_points(patch, grid, starts, s, k):
    """len(starts) points of the fixed model: complex amplitudes solved
    linearly for each set of positions (variable projection)."""
    n = len(starts)
    y = patch.ravel()
    def amplitudes(ps):
        a = np.stack([point(grid, p, s, k).ravel() for p in ps], 1)
        c, *_ = np.linalg.lstsq(a, y, rcond=None)
        return a, c
    def resid(x):
        a, c = amplitudes(x.reshape(n, 3))
        return stack(y - a @ c)
    r = least_squares(resid, np.concatenate(starts), method="lm")
    ps = r.x.reshape(n, 3)
    a, c = amplitudes(ps)
    return ps, c, float(np.sum(r.fun ** 2) / np.sum(np.abs(y) ** 2)), (y - a @ c).reshape(patch.shape)

zone_lo, zone_hi = origin + 0.6, far - 0.6
inside = lambda p: np.all(p >= zone_lo) and np.all(p <= zone_hi)
lateral = lambda a, b: math.hypot(a[0] - b[0], a[1] - b[1])
free, singles, pairs = [], [], []
with tempfile.TemporaryDirectory() as tmp:
    vols = {}
    for frame in frames:
        vols[frame] = complex_volume(frame, tmp)
    # 1. The model from isolated bubbles.
    isolated = []
    for frame in frames:
        bs = truth[frame]
        for i, b in enumerate(bs):
            others = [np.linalg.norm(b - o) for j, o in enumerate(bs) if j != i]
            if inside(b) and (not others or min(others) > 1.2):
                c = crop(vols[frame], b, np.array([4, 4, 3]))
                if c is not None:
                    isolated.append((frame, b, c))
    if os.environ.get("CALIBRATE", "truth") == "maxima":
        # As a real recording allows: the brightest isolated maxima, no
        # truth (their fitted place stands in for it).
        for frame in frames:
            m = np.abs(vols[frame])
            pad = np.pad(m, 1, constant_values=np.inf)
            peak = np.ones(m.shape, bool)
            for d in np.ndindex(3, 3, 3):
                if d != (1, 1, 1):
                    peak &= m >= pad[d[0]:d[0] + m.shape[0], d[1]:d[1] + m.shape[1], d[2]:d[2] + m.shape[2]]
            at = np.argwhere(peak & (m > 8 * np.median(m)))
            mm = origin + at * spacing
            amp = m[tuple(at.T)]
            for n, p in enumerate(mm):
                near = np.linalg.norm(mm - p, axis=1) < 1.2
                near[n] = False
                if inside(p) and not np.any(amp[near] > 0.25 * amp[n]):
                    c = crop(vols[frame], p, np.array([4, 4, 3]))
                    if c is not None:
                        x, left = fit_free(*c, p)
                        if left < 0.3:
                            free.append((x, left, x[:3]))
    else:
        for frame, b, (patch, grid) in isolated:
            x, left = fit_free(patch, grid, b)
            free.append((x, left, b))
    s = np.median([np.exp(x[3:6]) for x, _, _ in free], 0)
    k = np.median([x[6:9] for x, _, _ in free], 0)
    # How the phase slope moves with the position (least squares, R^2).
    at = np.array([np.concatenate([b, [1.0]]) for _, _, b in free])
    ks = np.array([x[6:9] for x, _, _ in free])
    coef, *_ = np.linalg.lstsq(at, ks, rcond=None)
    slope_r2 = (1 - np.sum((ks - at @ coef) ** 2, 0) / np.sum((ks - ks.mean(0)) ** 2, 0)).tolist()
    if os.environ.get("PHASE", "position") == "position":
        k = coef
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
        bs = truth[frame]
        for i in range(len(bs)):
            for j in range(i + 1, len(bs)):
                a, b = bs[i], bs[j]
                if not (inside(a) and inside(b) and lateral(a, b) < 0.6 and abs(a[2] - b[2]) < 0.2):
                    continue
                mid = 0.5 * (a + b)
                if any(np.linalg.norm(o - mid) < 1.0 for m, o in enumerate(bs) if m not in (i, j)):
                    continue
                c = crop(vols[frame], mid, np.array([6, 6, 3]))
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

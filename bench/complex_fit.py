"""Points fitted to the complex contrast image, for bench/ulm_pairs.py and
bench/ulm_pairs_tracked.py (numpy, scipy).

The image is `beamform volume --complex` of one recorded frame on the
region of a `ulm reconstruct` output (the AM contrast's delay-and-sum
before its magnitude: nearby echoes add linearly in it). A bubble's image
is modelled as c exp(-|(x - p) / s|^2 / 2) exp(i k.(x - p)): a Gaussian
envelope and a linear phase whose slope k turns with the position (the
aperture is seen from another side), k = (x, y, z, 1) K.
"""
import csv, json, os, subprocess, sys
from collections import defaultdict

import numpy as np
from scipy.optimize import least_squares

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Run:
    """A run folder's frames and truth, on a reconstruct output's region."""

    def __init__(self, run, out):
        self.run = run
        seq = json.load(open(f"{run}/sequence.json"))
        self.shape = (len(seq["events"]), seq["n_channels"], seq["n_samples"])
        self.wavelength_mm = seq["speed_of_sound_m_s"] / seq["probe"]["centre_frequency_hz"] * 1e3
        self.index = {int(r["frame"]): int(r["offset_bytes"]) for r in csv.DictReader(open(f"{run}/rf-index.csv"))}
        self.truth = defaultdict(list)
        for r in csv.DictReader(open(f"{run}/truth-bubbles.csv")):
            self.truth[int(r["frame"])].append((int(r["bubble"]), np.array([float(r["x_probe_mm"]), float(r["y_probe_mm"]), float(r["z_probe_mm"])])))
        region = json.load(open(f"{out}/chunks/run.json"))["region"]
        self.origin, self.spacing, dims = (np.array(region[k], float) for k in ("origin_mm", "spacing_mm", "dims"))
        self.dims = dims.astype(int)
        self.far = self.origin + (self.dims - 1) * self.spacing
        self.spec = ",".join(f"{self.origin[a]:.4f}:{self.far[a]:.4f}" for a in range(3)) + f"@{self.spacing[0]}"

    def inside(self, p, margin_mm=0.6):
        return bool(np.all(p >= self.origin + margin_mm) and np.all(p <= self.far - margin_mm))

    def complex_volume(self, frame, tmp):
        rf = np.memmap(f"{self.run}/rf.bin", dtype=np.int16, mode="r", offset=self.index[frame], shape=self.shape)
        np.save(f"{tmp}/rf.npy", np.asarray(rf))
        r = subprocess.run([os.path.join(ROOT, "target/release/beamform"), "volume", "--rf", f"{tmp}/rf.npy", "--sequence", f"{self.run}/sequence.json",
                            "--grid", self.spec, "--contrast", "am", "--beamformer", "das", "--kernel", "avx2", "--envelope-fwhm-mm", "0.2",
                            "--threads", "2", "--complex", "--out", f"{tmp}/iq.npy"], capture_output=True, text=True)
        if r.returncode != 0:
            sys.exit(f"beamform volume: {r.stderr}")
        v = np.load(f"{tmp}/iq.npy")
        assert tuple(v.shape) == tuple(self.dims), (v.shape, self.dims)
        return v

    def crop(self, v, centre, half):
        """The voxels within `half` of the one nearest `centre`, and their
        positions (None where that reaches past the region)."""
        c = np.round((centre - self.origin) / self.spacing).astype(int)
        lo, hi = c - half, c + half + 1
        if np.any(lo < 0) or np.any(hi > self.dims):
            return None
        sl = tuple(slice(lo[a], hi[a]) for a in range(3))
        grid = np.stack(np.meshgrid(*[self.origin[a] + self.spacing[a] * np.arange(lo[a], hi[a]) for a in range(3)], indexing="ij"), -1)
        return v[sl], grid

    def isolated_maxima(self, v, apart_mm=1.2):
        """The maxima 8 times the median magnitude with no other above a
        quarter of theirs within `apart_mm`, inside the zone."""
        m = np.abs(v)
        at = np.argwhere(peaks(m) & (m > 8 * np.median(m)))
        mm = self.origin + at * self.spacing
        amp = m[tuple(at.T)]
        for n, p in enumerate(mm):
            near = np.linalg.norm(mm - p, axis=1) < apart_mm
            near[n] = False
            if self.inside(p) and not np.any(amp[near] > 0.25 * amp[n]):
                yield p


def peaks(m):
    """The voxels of `m` not below any of their 26 neighbours (none on
    the faces)."""
    pad = np.pad(m, 1, constant_values=np.inf)
    peak = np.ones(m.shape, bool)
    for d in np.ndindex(3, 3, 3):
        if d != (1, 1, 1):
            peak &= m >= pad[d[0]:d[0] + m.shape[0], d[1]:d[1] + m.shape[1], d[2]:d[2] + m.shape[2]]
    return peak


def point(grid, p, s, k):
    """One point's image; k a phase slope, or a (4, 3) map from the
    position (x, y, z, 1) to one."""
    d = grid - p
    if np.ndim(k) == 2:
        k = np.concatenate([p, [1.0]]) @ k
    return np.exp(-0.5 * np.sum((d / s) ** 2, -1) + 1j * np.sum(d * k, -1))


def stack(z):
    return np.concatenate([z.real.ravel(), z.imag.ravel()])


def fit_free(patch, grid, p0):
    """One point, every parameter free: position, envelope, phase slope;
    the parameters and the share of the patch's energy left."""
    def resid(x):
        p, s, k, c = x[:3], np.exp(x[3:6]), x[6:9], x[9] + 1j * x[10]
        return stack(patch - c * point(grid, p, s, k))
    a = patch[tuple(np.array(patch.shape) // 2)]
    x0 = np.concatenate([p0, np.log([0.17, 0.17, 0.09]), [0, 0, 0], [a.real, a.imag]])
    r = least_squares(resid, x0, method="lm")
    return r.x, float(np.sum(r.fun ** 2) / np.sum(np.abs(patch) ** 2))


def fit_points(patch, grid, starts, s, k):
    """len(starts) points of the fixed model, complex amplitudes solved
    linearly for each set of positions (variable projection): positions,
    amplitudes, the share of the energy left, the residual."""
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


def model(free, phase="position"):
    """The fixed model from free fits [(parameters, energy left, place)]:
    the median envelope, and the phase slope as a linear function of the
    place (phase="constant": the median slope); with the slope's R^2 on
    the place per axis."""
    s = np.median([np.exp(x[3:6]) for x, _, _ in free], 0)
    at = np.array([np.concatenate([b, [1.0]]) for _, _, b in free])
    ks = np.array([x[6:9] for x, _, _ in free])
    coef, *_ = np.linalg.lstsq(at, ks, rcond=None)
    r2 = (1 - np.sum((ks - at @ coef) ** 2, 0) / np.sum((ks - ks.mean(0)) ** 2, 0)).tolist()
    return s, (coef if phase == "position" else np.median(ks, 0)), ks, r2

#!/usr/bin/env python3
"""tandem's beamformer and registration side by side with what researchers
use today, on the same data, in one run:

- beamforming: PyMUST's dasmtx3 (sparse DAS matrix, linear interpolation,
  I/Q from rf2iq) against `beamform volume`, on one simulated RF frame of the
  default phantom (1024 elements, one plane wave), the paper's tracking cube
  (31^3 voxels at 0.4 mm around the landmark at 25 mm). Agreement: Pearson
  correlation of the two envelope volumes. Time: median of repeated runs;
  PyMUST's matrix build and its product are timed apart (the product alone
  is what it costs per frame once the matrix exists).
- registration: SimpleITK's regular-step gradient descent (translation,
  mean squares, 3 levels shrink 4/2/1) against `register pair`, on pairs of
  our cubes whose probe was moved by a known offset. Error against the
  known shift, and time.

Needs: `cargo build --release` first; `pip install pymust SimpleITK nibabel`.
Run: `python3 bench/compare_peers.py` (prints a Markdown table and one JSON
line; about a minute on 2 cores).
"""

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release")
GRID = "-6:6,-6:6,19:31@0.4"  # the paper's cube: 31 voxels of 0.4 mm a side
REPEAT = 5


def tool(*args):
    out = subprocess.run([os.path.join(BIN, args[0]), *args[1:]], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{args[0]} failed: {out.stderr}")
    return json.loads(out.stdout)


def median_s(f, n=REPEAT):
    f()
    t = []
    for _ in range(n):
        s = time.perf_counter()
        f()
        t.append(time.perf_counter() - s)
    return statistics.median(t)


def ours_volume(rf, seq, out):
    """Our beamformer: median of REPEAT runs of the beamforming itself."""
    ms = [tool("beamform", "volume", "--rf", rf, "--sequence", seq, "--grid", GRID, "--envelope-fwhm-mm", "0", "--out", out)["beamform_ms"] for _ in range(REPEAT)]
    import nibabel

    return np.asarray(nibabel.load(out).get_fdata(), dtype=np.float64), statistics.median(ms)


def pymust_volume(rf_path, seq_path):
    import pymust

    seq = json.load(open(seq_path))
    frame = np.load(rf_path)
    # The multiplexed frame as one full-aperture receive: the channels of
    # every full-aperture transmit, one per element (what our beamformer
    # composes for B-mode).
    full = [e for e, ev in enumerate(seq["events"]) if ev["role"] == "full"]
    rows = [frame[e, : len(seq["events"][e]["rx_channel_elements"])] for e in full]
    rf = np.concatenate(rows, axis=0).astype(np.float64).T  # (samples, channels)
    elements = [el for e in full for el in seq["events"][e]["rx_channel_elements"]]
    pos = np.asarray(seq["probe"]["element_positions_mm"], dtype=np.float64)[elements] * 1e-3
    param = pymust.utils.Param()
    param.fs = seq["sampling_frequency_hz"]
    param.fc = seq["probe"]["centre_frequency_hz"]
    param.c = seq["speed_of_sound_m_s"]
    param.t0 = np.array([[seq["t0_s"]]])
    param.elements = pos[:, :2].T.copy()
    param.fnumber = np.array([1.0, 1.0])
    param.width, param.height = (v * 1e-3 for v in seq["probe"]["element_size_mm"])
    ax = np.arange(31) * 0.4e-3
    x, y, z = np.meshgrid(ax - 6e-3, ax - 6e-3, ax + 19e-3, indexing="ij")
    delays = np.zeros((1, rf.shape[1]))
    iq = pymust.rf2iq(rf, param.fs, param.fc)
    t_iq = median_s(lambda: pymust.rf2iq(rf, param.fs, param.fc), 3)
    m_holder = {}

    def build():
        # CSR for the product (dasmtx3 returns COO), as a user would.
        m_holder["m"] = pymust.dasmtx3(1j * np.array(iq.shape), x, y, z, delays, param).tocsr()

    t_build = median_s(build, 2)
    m = m_holder["m"]
    flat = iq.reshape(-1, order="F")
    t_apply = median_s(lambda: m @ flat)
    # Rows follow the points in Fortran order (MATLAB's x(:)).
    env = np.abs((m @ flat).reshape(x.shape, order="F"))
    return env, t_iq, t_build, t_apply


def sitk_register(fixed_path, moving_path):
    import SimpleITK as sitk

    fixed = sitk.ReadImage(fixed_path, sitk.sitkFloat32)
    moving = sitk.ReadImage(moving_path, sitk.sitkFloat32)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetOptimizerAsRegularStepGradientDescent(learningRate=0.5, minStep=1e-4, numberOfIterations=200)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetShrinkFactorsPerLevel([4, 2, 1])
    reg.SetSmoothingSigmasPerLevel([2, 1, 0])
    reg.SetInitialTransform(sitk.TranslationTransform(3))
    t = {}

    def run():
        t["tx"] = reg.Execute(fixed, moving)

    secs = median_s(run, 3)
    # The transform maps fixed points into the moving image, so its offset
    # is the content's move; ITK works in LPS, NIfTI in RAS: x and y flip.
    off = np.array(t["tx"].GetParameters())
    return off * np.array([-1.0, -1.0, 1.0]), secs


def main():
    work = tempfile.mkdtemp(prefix="tandem-peers-")
    rf0, seq = os.path.join(work, "rf0.npy"), os.path.join(work, "sequence.json")
    tool("acquire", "frame", "--out", rf0, "--sequence-out", seq)
    ours, ours_ms = ours_volume(rf0, seq, os.path.join(work, "ours.nii"))
    theirs, t_iq, t_build, t_apply = pymust_volume(rf0, seq)
    corr = float(np.corrcoef(ours.ravel(), theirs.ravel())[0, 1])

    # Registration: probe offsets of up to a voxel and a half, both ways.
    offsets = [[0.3, 0.0, 0.0], [0.0, -0.25, 0.1], [-0.45, 0.2, -0.15], [0.15, 0.35, 0.2]]
    reg = []
    fixed = os.path.join(work, "fixed.nii")
    tool("beamform", "volume", "--rf", rf0, "--sequence", seq, "--grid", GRID, "--out", fixed)
    for i, off in enumerate(offsets):
        rf = os.path.join(work, f"rf{i + 1}.npy")
        tool("acquire", "frame", "--out", rf, "--sequence-out", os.path.join(work, "s.json"), "--probe-offset-mm", ",".join(map(str, off)))
        moving = os.path.join(work, f"moving{i}.nii")
        tool("beamform", "volume", "--rf", rf, "--sequence", seq, "--grid", GRID, "--out", moving)
        truth = -np.array(off)  # the probe moved: the content moves the other way
        ms = []
        for _ in range(REPEAT):
            r = tool("register", "pair", "--fixed", fixed, "--moving", moving)
            ms.append(r["ms"])
        d_ours = np.array(r["displacement_mm"])
        d_sitk, s_sitk = sitk_register(fixed, moving)
        reg.append({"truth_mm": truth.tolist(), "ours_mm": d_ours.tolist(), "ours_ms": statistics.median(ms), "sitk_mm": d_sitk.tolist(), "sitk_ms": s_sitk * 1e3})

    err = lambda k: float(np.sqrt(np.mean([np.sum((np.array(r[k]) - np.array(r["truth_mm"])) ** 2) / 3 for r in reg])) / 0.4)
    result = {
        "beamform": {"ours_ms": ours_ms, "pymust_rf2iq_ms": t_iq * 1e3, "pymust_matrix_build_ms": t_build * 1e3, "pymust_apply_ms": t_apply * 1e3, "envelope_correlation": corr},
        "register": {"pairs": reg, "ours_rms_error_voxels": err("ours_mm"), "sitk_rms_error_voxels": err("sitk_mm"), "ours_median_ms": statistics.median(r["ours_ms"] for r in reg), "sitk_median_ms": statistics.median(r["sitk_ms"] for r in reg)},
    }
    b, g = result["beamform"], result["register"]
    print("| comparison | tandem | peer | ratio (peer / tandem) |")
    print("| --- | --- | --- | --- |")
    print(f"| beamform a 31^3 cube, per frame | {b['ours_ms']:.1f} ms | PyMUST: rf2iq {b['pymust_rf2iq_ms']:.0f} ms + DAS-matrix product {b['pymust_apply_ms']:.0f} ms (matrix built once in {b['pymust_matrix_build_ms']:.0f} ms) | {(b['pymust_rf2iq_ms'] + b['pymust_apply_ms']) / b['ours_ms']:.1f} |")
    print(f"| envelope agreement (Pearson) | {b['envelope_correlation']:.3f} | | |")
    print(f"| register a pair | {g['ours_median_ms']:.2f} ms, {g['ours_rms_error_voxels']:.3f} voxel RMS | SimpleITK RSGD 3 levels: {g['sitk_median_ms']:.1f} ms, {g['sitk_rms_error_voxels']:.3f} voxel RMS | {g['sitk_median_ms'] / g['ours_median_ms']:.0f} (time) |")
    print(json.dumps(result))


if __name__ == "__main__":
    main()

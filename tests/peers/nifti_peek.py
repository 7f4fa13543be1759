#!/usr/bin/env python3
"""Every NIfTI in a folder as nibabel reads it, one JSON object:

    nifti_peek.py FOLDER

For each `*.nii` and `*.nii.gz`: its shape, the spacing and origin of its
affine (mm; nibabel's RAS), the spatial unit in its header, and whether
every voxel is finite.
"""

import glob
import json
import os
import sys

import nibabel as nib
import numpy as np

out = {}
for path in sorted(glob.glob(os.path.join(sys.argv[1], "*.nii")) + glob.glob(os.path.join(sys.argv[1], "*.nii.gz"))):
    img = nib.load(path)
    affine = img.affine
    data = np.asarray(img.dataobj)
    out[os.path.basename(path)] = {
        "shape": list(data.shape),
        "spacing_mm": np.sqrt((affine[:3, :3] ** 2).sum(axis=0)).tolist(),
        "origin_mm": affine[:3, 3].tolist(),
        "unit": img.header.get_xyzt_units()[0],
        "finite": bool(np.isfinite(data).all()),
    }
print(json.dumps(out))

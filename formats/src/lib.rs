//! Files researchers bring and take away.
//!
//! - NIfTI-1 volumes (`.nii`, `.nii.gz`): what 3D Slicer, ITK-SNAP, nibabel
//!   and SimpleITK open. A [`Volume`] is written with its spacing and origin
//!   in both the sform and the qform, in millimetres, so every reader places
//!   it where it is. The axes are the probe's: x lateral, y elevational,
//!   z depth (stored as NIfTI's first, second and third world axes).
//! - NumPy `.npy` arrays: channel data in and out, `int16`, C order.

use ndarray::{Array, IxDyn};

use nifti::{IntoNdArray, NiftiHeader, NiftiObject, ReaderOptions, writer::WriterOptions};
use std::path::{Path, PathBuf};

/// A scalar volume on a regular grid, z (depth) fastest: the layout of
/// every volume in tandem, index `z + nz * (y + ny * x)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    pub data: Vec<f32>,
    pub dims: [usize; 3],
    pub spacing_mm: [f64; 3],
    /// Where voxel (0, 0, 0)'s centre is, mm.
    pub origin_mm: [f64; 3],
}

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: {why}")]
    Nifti { path: PathBuf, why: String },
    #[error("{path}: {why}")]
    Npy { path: PathBuf, why: String },
    #[error("{path}: {why}")]
    Invalid { path: PathBuf, why: String },
}

impl Volume {
    /// Checks that the data fills the grid and the spacing is a spacing.
    pub fn check(&self) -> Result<(), String> {
        let n: usize = self.dims.iter().product();
        if n == 0 {
            return Err(format!("a grid of {:?} voxels has none", self.dims));
        }
        if self.data.len() != n {
            return Err(format!("{} values for a grid of {:?} = {n} voxels", self.data.len(), self.dims));
        }
        if !self.spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!("spacing {:?} mm: each must be finite and positive", self.spacing_mm));
        }
        if !self.origin_mm.iter().all(|o| o.is_finite()) {
            return Err(format!("origin {:?} mm is not finite", self.origin_mm));
        }
        Ok(())
    }
}

/// Writes `v` as NIfTI-1 (gzipped when the name ends in `.gz`).
pub fn write_nifti(path: &Path, v: &Volume) -> Result<(), FormatError> {
    let bad = |why: String| FormatError::Nifti { path: path.into(), why };
    v.check().map_err(bad)?;
    let [nx, ny, nz] = v.dims;
    // z fastest is C order for an [x, y, z] index.
    let array = Array::from_shape_vec((nx, ny, nz), v.data.clone()).map_err(|e| bad(e.to_string()))?;
    let (s, o) = (v.spacing_mm, v.origin_mm);
    let mut header = NiftiHeader {
        dim: [3, nx as u16, ny as u16, nz as u16, 1, 1, 1, 1],
        pixdim: [1.0, s[0] as f32, s[1] as f32, s[2] as f32, 1.0, 1.0, 1.0, 1.0],
        // Millimetres (2), seconds (8).
        xyzt_units: 2 | 8,
        // Scanner coordinates (1) in both forms; no rotation.
        sform_code: 1,
        qform_code: 1,
        srow_x: [s[0] as f32, 0.0, 0.0, o[0] as f32],
        srow_y: [0.0, s[1] as f32, 0.0, o[1] as f32],
        srow_z: [0.0, 0.0, s[2] as f32, o[2] as f32],
        quatern_b: 0.0,
        quatern_c: 0.0,
        quatern_d: 0.0,
        quatern_x: o[0] as f32,
        quatern_y: o[1] as f32,
        quatern_z: o[2] as f32,
        ..NiftiHeader::default()
    };
    header.descrip = b"tandem: probe frame, x lateral, y elevational, z depth, mm".to_vec();
    if nx > u16::MAX as usize || ny > u16::MAX as usize || nz > u16::MAX as usize {
        return Err(bad(format!("{:?} voxels: NIfTI-1 holds at most 65535 along an axis", v.dims)));
    }
    WriterOptions::new(path).reference_header(&header).write_nifti(&array).map_err(|e| bad(e.to_string()))
}

/// Reads a 3-D NIfTI volume (any scalar type, scaling applied) as f32.
/// Spacing and origin come from the sform when set, else the qform, else
/// `pixdim` with the origin at zero; a rotated affine is refused (tandem's
/// volumes are axis-aligned with the probe).
pub fn read_nifti(path: &Path) -> Result<Volume, FormatError> {
    let bad = |why: String| FormatError::Nifti { path: path.into(), why };
    let obj = ReaderOptions::new().read_file(path).map_err(|e| bad(e.to_string()))?;
    let h = obj.header().clone();
    let ndim = h.dim[0] as usize;
    let extra: usize = h.dim[4..=ndim.min(7)].iter().map(|&d| d as usize).product::<usize>().max(1);
    if !(3..=7).contains(&ndim) || extra != 1 {
        return Err(bad(format!("a 3-D volume is expected; this one has dim {:?}", &h.dim[..=ndim.min(7)])));
    }
    let dims = [h.dim[1] as usize, h.dim[2] as usize, h.dim[3] as usize];
    let array = obj.into_volume().into_ndarray::<f32>().map_err(|e| bad(e.to_string()))?;
    if array.shape() != dims {
        return Err(bad(format!("the data's shape {:?} is not the header's {dims:?}", array.shape())));
    }
    // z fastest: the logical order of an [x, y, z] array.
    let data: Vec<f32> = array.iter().copied().collect();
    let (spacing_mm, origin_mm) = if h.sform_code > 0 {
        let rows = [h.srow_x, h.srow_y, h.srow_z];
        for (i, r) in rows.iter().enumerate() {
            for (j, &v) in r[..3].iter().enumerate() {
                if i != j && v.abs() > 1e-6 * r[i].abs().max(1e-12) {
                    return Err(bad("the sform rotates or shears the grid: only axis-aligned volumes are read".into()));
                }
            }
        }
        ([rows[0][0] as f64, rows[1][1] as f64, rows[2][2] as f64], [rows[0][3] as f64, rows[1][3] as f64, rows[2][3] as f64])
    } else {
        let s = [h.pixdim[1] as f64, h.pixdim[2] as f64, h.pixdim[3] as f64];
        let o = if h.qform_code > 0 { [h.quatern_x as f64, h.quatern_y as f64, h.quatern_z as f64] } else { [0.0; 3] };
        (s, o)
    };
    // Metres or micrometres on disk become millimetres.
    let unit = match h.xyzt_units & 0x07 {
        1 => 1000.0,
        3 => 1e-3,
        _ => 1.0,
    };
    let spacing_mm = spacing_mm.map(|s| s.abs() * unit);
    let origin_mm = origin_mm.map(|o| o * unit);
    let v = Volume { data, dims, spacing_mm, origin_mm };
    v.check().map_err(bad)?;
    if let Some(i) = v.data.iter().position(|x| !x.is_finite()) {
        return Err(FormatError::Invalid { path: path.into(), why: format!("voxel {i} is {}: a volume must be finite", v.data[i]) });
    }
    Ok(v)
}

/// Reads an `int16` `.npy` array; returns its values (C order) and shape.
pub fn read_npy_i16(path: &Path) -> Result<(Vec<i16>, Vec<usize>), FormatError> {
    let bad = |why: String| FormatError::Npy { path: path.into(), why };
    let array: Array<i16, IxDyn> = ndarray_npy::read_npy(path).map_err(|e| {
        let text = e.to_string();
        if text.contains("type") || text.contains("descr") {
            bad(format!("{text}: channel data must be int16 (numpy: `rf.astype(np.int16)`, scaled to the int16 range)"))
        } else {
            bad(text)
        }
    })?;
    let shape = array.shape().to_vec();
    let data = if array.is_standard_layout() { array.into_raw_vec_and_offset().0 } else { array.iter().copied().collect() };
    Ok((data, shape))
}

/// Reads complex baseband channel data from `.npy`: `complex64` of shape
/// `(events, channels, samples)`, or `float32` of shape `(events, channels,
/// samples, 2)` (real, imaginary last). Returns the interleaved `(re, im)`
/// values and the shape without the pair axis.
pub fn read_npy_iq(path: &Path) -> Result<(Vec<f32>, Vec<usize>), FormatError> {
    let bad = |why: String| FormatError::Npy { path: path.into(), why };
    let advice = "IQ channel data must be complex64 of shape (events, channels, samples) or float32 of shape (events, channels, samples, 2) (numpy: `iq.astype(np.complex64)`)";
    if let Ok(array) = ndarray_npy::read_npy::<_, Array<num_complex::Complex32, IxDyn>>(path) {
        let shape = array.shape().to_vec();
        let data = array.iter().flat_map(|c| [c.re, c.im]).collect();
        return Ok((data, shape));
    }
    let array: Array<f32, IxDyn> = ndarray_npy::read_npy(path).map_err(|e| bad(format!("{e}: {advice}")))?;
    let mut shape = array.shape().to_vec();
    if shape.last() != Some(&2) {
        return Err(bad(format!("float32 of shape {shape:?}: {advice}")));
    }
    shape.pop();
    Ok((array.iter().copied().collect(), shape))
}

/// Writes interleaved `(re, im)` values as a `complex64` `.npy` array of
/// `shape` (without the pair axis).
pub fn write_npy_iq(path: &Path, data: &[f32], shape: &[usize]) -> Result<(), FormatError> {
    let bad = |why: String| FormatError::Npy { path: path.into(), why };
    let values: Vec<num_complex::Complex32> = data.chunks_exact(2).map(|p| num_complex::Complex32::new(p[0], p[1])).collect();
    let array = Array::from_shape_vec(IxDyn(shape), values).map_err(|e| bad(e.to_string()))?;
    ndarray_npy::write_npy(path, &array).map_err(|e| bad(e.to_string()))
}

/// Writes `data` (C order) as an `int16` `.npy` array of `shape`.
pub fn write_npy_i16(path: &Path, data: &[i16], shape: &[usize]) -> Result<(), FormatError> {
    let bad = |why: String| FormatError::Npy { path: path.into(), why };
    let array = Array::from_shape_vec(IxDyn(shape), data.to_vec()).map_err(|e| bad(e.to_string()))?;
    ndarray_npy::write_npy(path, &array).map_err(|e| bad(e.to_string()))
}

/// The header of an `int16` `.npy` (version 1.0, C order) of `shape`, for
/// an array written in pieces after it (frames streamed to disk): the dict
/// padded with spaces and a newline so the data starts at a multiple of 64
/// bytes, as numpy writes it.
pub fn npy_i16_header(shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|n| n.to_string()).collect();
    // A 1-tuple needs its trailing comma.
    let tuple = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let dict = format!("{{'descr': '<i2', 'fortran_order': False, 'shape': {tuple}, }}");
    let total = (10 + dict.len() + 1).div_ceil(64) * 64;
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    h.extend(((total - 10) as u16).to_le_bytes());
    h.extend(dict.as_bytes());
    h.resize(total - 1, b' ');
    h.push(b'\n');
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One test's folder, removed when the test ends.
    struct Scratch(PathBuf);

    impl Scratch {
        fn new(test: &str) -> Scratch {
            let d = std::env::temp_dir().join(format!("tandem-formats-{}-{test}", std::process::id()));
            std::fs::create_dir_all(&d).unwrap();
            Scratch(d)
        }

        fn file(&self, name: &str) -> PathBuf {
            self.0.join(name)
        }
    }

    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    #[test]
    fn a_volume_round_trips_with_its_grid_through_nii_and_nii_gz() {
        let dir = Scratch::new("volume");
        let dims = [5, 4, 3];
        let data: Vec<f32> = (0..60).map(|i| i as f32 * 0.5 - 3.0).collect();
        let v = Volume { data, dims, spacing_mm: [0.3, 0.3, 0.4], origin_mm: [-6.0, -5.85, 18.8] };
        for name in ["v.nii", "v.nii.gz"] {
            let p = dir.file(name);
            write_nifti(&p, &v).unwrap();
            let back = read_nifti(&p).unwrap();
            assert_eq!(back.dims, v.dims);
            assert_eq!(back.data, v.data, "{name}: z fastest both ways");
            for a in 0..3 {
                assert!((back.spacing_mm[a] - v.spacing_mm[a]).abs() < 1e-6);
                assert!((back.origin_mm[a] - v.origin_mm[a]).abs() < 1e-5);
            }
        }
        let bad = Volume { data: vec![0.0; 3], ..v.clone() };
        assert!(write_nifti(&dir.file("bad.nii"), &bad).unwrap_err().to_string().contains("3 values for a grid"));
        let nan = Volume {
            data: {
                let mut d = v.data.clone();
                d[7] = f32::NAN;
                d
            },
            ..v
        };
        write_nifti(&dir.file("nan.nii"), &nan).unwrap();
        assert!(read_nifti(&dir.file("nan.nii")).unwrap_err().to_string().contains("voxel 7 is NaN"));
    }

    #[test]
    fn an_array_streamed_after_its_header_reads_back_as_written() {
        let dir = Scratch::new("stream");
        for shape in [vec![24], vec![2, 3, 4], vec![1, 2, 3, 2, 2]] {
            let p = dir.file("s.npy");
            let header = npy_i16_header(&shape);
            assert_eq!(header.len() % 64, 0);
            let data: Vec<i16> = (0..24).map(|i| i * 7 - 80).collect();
            let mut bytes = header;
            for x in &data {
                bytes.extend(x.to_le_bytes());
            }
            std::fs::write(&p, bytes).unwrap();
            assert_eq!(read_npy_i16(&p).unwrap(), (data, shape));
        }
    }

    #[test]
    fn channel_data_round_trips_and_other_types_are_refused_with_advice() {
        let dir = Scratch::new("rf");
        let p = dir.file("rf.npy");
        let data: Vec<i16> = (0..24).map(|i| i * 100 - 1000).collect();
        write_npy_i16(&p, &data, &[2, 3, 4]).unwrap();
        let (back, shape) = read_npy_i16(&p).unwrap();
        assert_eq!((back, shape), (data, vec![2, 3, 4]));
        let f = dir.file("rf-f32.npy");
        ndarray_npy::write_npy(&f, &Array::<f32, _>::zeros(IxDyn(&[2, 2]))).unwrap();
        let e = read_npy_i16(&f).unwrap_err().to_string();
        assert!(e.contains("int16"), "{e}");
    }

    #[test]
    fn iq_reads_as_complex64_or_float32_pairs() {
        let dir = Scratch::new("iq");
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        let c = dir.file("iq-c64.npy");
        write_npy_iq(&c, &data, &[1, 3, 4]).unwrap();
        assert_eq!(read_npy_iq(&c).unwrap(), (data.clone(), vec![1, 3, 4]));
        let f = dir.file("iq-f32.npy");
        ndarray_npy::write_npy(&f, &Array::from_shape_vec(IxDyn(&[1, 3, 4, 2]), data.clone()).unwrap()).unwrap();
        assert_eq!(read_npy_iq(&f).unwrap(), (data, vec![1, 3, 4]));
        // Int16 is RF, not IQ.
        let rf = dir.file("iq-i16.npy");
        ndarray_npy::write_npy(&rf, &Array::<i16, _>::zeros(IxDyn(&[1, 3, 4]))).unwrap();
        let e = read_npy_iq(&rf).unwrap_err().to_string();
        assert!(e.contains("complex64") && !e.contains("No such file"), "{e}");
        let odd = dir.file("iq-odd.npy");
        ndarray_npy::write_npy(&odd, &Array::<f32, _>::zeros(IxDyn(&[2, 3]))).unwrap();
        assert!(read_npy_iq(&odd).unwrap_err().to_string().contains("shape [2, 3]"));
    }
}

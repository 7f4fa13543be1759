//! The three contents tandem sends: IMAGE, TRANSFORM and STATUS (version 1
//! layouts, unchanged in versions 2 and 3), and their readers, which the
//! tests and any receiver written in Rust use.

use crate::IgtlError;

/// IMAGE's own header before the voxels.
pub const IMAGE_HEADER_BYTES: usize = 72;
pub const TRANSFORM_BYTES: usize = 48;
/// STATUS before its message: code, sub-code and a 20-byte error name.
pub const STATUS_HEADER_BYTES: usize = 30;

/// The frame an IMAGE's axes and position are given in. Slicer's world is
/// RAS; a receiver turns an LPS image into it by negating x and y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Coordinates {
    Ras = 1,
    Lps = 2,
}

/// A scalar volume's place: voxel (i, j, k) is at
/// `origin + i spacing_i d_i + j spacing_j d_j + k spacing_k d_k`, i fastest in
/// memory.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageGeometry {
    /// Voxels along i, j and k.
    pub size: [u16; 3],
    /// The i, j and k axes as unit vectors in `coordinates`.
    pub directions: [[f64; 3]; 3],
    pub spacing_mm: [f64; 3],
    /// The centre of voxel (0, 0, 0).
    pub origin_mm: [f64; 3],
    pub coordinates: Coordinates,
}

impl ImageGeometry {
    /// The volume's centre, which is what IMAGE carries as its position
    /// (P): voxel ((n_i - 1) / 2, (n_j - 1) / 2, (n_k - 1) / 2), as the
    /// OpenIGTLink library, Slicer and pyigtl compute it.
    pub fn centre_mm(&self) -> [f64; 3] {
        let mut c = self.origin_mm;
        for a in 0..3 {
            let half = (self.size[a] as f64 - 1.0) / 2.0 * self.spacing_mm[a];
            for r in 0..3 {
                c[r] += half * self.directions[a][r];
            }
        }
        c
    }

    /// The 4 x 4 matrix from (i, j, k, 1) to the frame, mm: pyigtl's
    /// `ijk_to_world_matrix`, Slicer's IJKToRAS for an RAS image.
    pub fn ijk_to_frame(&self) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        for r in 0..3 {
            for a in 0..3 {
                m[r][a] = self.directions[a][r] * self.spacing_mm[a];
            }
            m[r][3] = self.origin_mm[r];
        }
        m[3][3] = 1.0;
        m
    }

    fn voxels(&self) -> usize {
        self.size.iter().map(|&n| n as usize).product()
    }
}

/// An IMAGE's content: the 72-byte image header (version 1, one component,
/// scalar type 10 = float32, voxels little-endian (E = 2), the axes scaled
/// by the spacing, the centre, a sub-volume that is the whole volume), then
/// the voxels, i fastest.
pub fn image_content(geometry: &ImageGeometry, voxels: &[f32]) -> Result<Vec<u8>, IgtlError> {
    if voxels.len() != geometry.voxels() {
        return Err(IgtlError::Malformed(format!("{} voxels for a {:?} image", voxels.len(), geometry.size)));
    }
    if geometry.spacing_mm.iter().any(|&s| !(s > 0.0 && s.is_finite())) {
        return Err(IgtlError::Malformed(format!("spacing {:?} mm: each must be positive", geometry.spacing_mm)));
    }
    let mut out = Vec::with_capacity(IMAGE_HEADER_BYTES + 4 * voxels.len());
    out.extend_from_slice(&1u16.to_be_bytes());
    out.extend_from_slice(&[1, 10, 2, geometry.coordinates as u8]);
    for n in geometry.size {
        out.extend_from_slice(&n.to_be_bytes());
    }
    for a in 0..3 {
        for r in 0..3 {
            out.extend_from_slice(&((geometry.directions[a][r] * geometry.spacing_mm[a]) as f32).to_be_bytes());
        }
    }
    for c in geometry.centre_mm() {
        out.extend_from_slice(&(c as f32).to_be_bytes());
    }
    out.extend_from_slice(&[0; 6]);
    for n in geometry.size {
        out.extend_from_slice(&n.to_be_bytes());
    }
    debug_assert_eq!(out.len(), IMAGE_HEADER_BYTES);
    for v in voxels {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Ok(out)
}

/// An IMAGE read back: its geometry (the origin recovered from the centre)
/// and its float32 voxels. Other scalar types and sub-volumes are refused:
/// tandem sends neither.
pub fn read_image(content: &[u8]) -> Result<(ImageGeometry, Vec<f32>), IgtlError> {
    if content.len() < IMAGE_HEADER_BYTES {
        return Err(IgtlError::Malformed(format!("an IMAGE of {} bytes has no room for its 72-byte image header", content.len())));
    }
    let (components, scalar, endian, coordinates) = (content[2], content[3], content[4], content[5]);
    if components != 1 || scalar != 10 {
        return Err(IgtlError::Unsupported(format!("IMAGE with {components} components of scalar type {scalar} (only 1 of float32, type 10, is read)")));
    }
    let coordinates = match coordinates {
        1 => Coordinates::Ras,
        2 => Coordinates::Lps,
        o => return Err(IgtlError::Malformed(format!("IMAGE coordinate system {o} (1 = RAS, 2 = LPS)"))),
    };
    let u16_at = |i: usize| u16::from_be_bytes([content[i], content[i + 1]]);
    let f32_at = |i: usize| f32::from_be_bytes(content[i..i + 4].try_into().expect("4 bytes")) as f64;
    let size = [u16_at(6), u16_at(8), u16_at(10)];
    let mut directions = [[0.0; 3]; 3];
    let mut spacing_mm = [0.0; 3];
    for a in 0..3 {
        let v: Vec<f64> = (0..3).map(|r| f32_at(12 + 12 * a + 4 * r)).collect();
        spacing_mm[a] = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if !(spacing_mm[a] > 0.0) {
            return Err(IgtlError::Malformed(format!("IMAGE axis {a} has no length")));
        }
        for r in 0..3 {
            directions[a][r] = v[r] / spacing_mm[a];
        }
    }
    let centre = [f32_at(48), f32_at(52), f32_at(56)];
    if [u16_at(60), u16_at(62), u16_at(64)] != [0; 3] || [u16_at(66), u16_at(68), u16_at(70)] != size {
        return Err(IgtlError::Unsupported("an IMAGE sub-volume (only whole volumes are read)".into()));
    }
    let mut geometry = ImageGeometry { size, directions, spacing_mm, origin_mm: [0.0; 3], coordinates };
    let offset = geometry.centre_mm();
    geometry.origin_mm = [centre[0] - offset[0], centre[1] - offset[1], centre[2] - offset[2]];
    let data = &content[IMAGE_HEADER_BYTES..];
    if data.len() != 4 * geometry.voxels() {
        return Err(IgtlError::Malformed(format!("{} bytes of voxels for a {size:?} float32 image", data.len())));
    }
    let voxels = data
        .chunks_exact(4)
        .map(|b| {
            let b: [u8; 4] = b.try_into().expect("4 bytes");
            if endian == 1 { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) }
        })
        .collect();
    Ok((geometry, voxels))
}

/// A rigid pose: `rotation[r][c]` (row r, column c) and the translation,
/// mm. The protocol writes the matrix column by column: R11 R21 R31 R12 R22
/// R32 R13 R23 R33 TX TY TZ, each a big-endian float32.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: [[f64; 3]; 3],
    pub translation_mm: [f64; 3],
}

impl Pose {
    pub fn translation(translation_mm: [f64; 3]) -> Pose {
        Pose { rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation_mm }
    }
}

pub fn transform_content(pose: &Pose) -> [u8; TRANSFORM_BYTES] {
    let mut out = [0u8; TRANSFORM_BYTES];
    let values = (0..3).flat_map(|c| (0..3).map(move |r| (r, c))).map(|(r, c)| pose.rotation[r][c]).chain(pose.translation_mm);
    for (i, v) in values.enumerate() {
        out[4 * i..4 * i + 4].copy_from_slice(&(v as f32).to_be_bytes());
    }
    out
}

pub fn read_transform(content: &[u8]) -> Result<Pose, IgtlError> {
    if content.len() != TRANSFORM_BYTES {
        return Err(IgtlError::Malformed(format!("a TRANSFORM of {} bytes (it has 48)", content.len())));
    }
    let v = |i: usize| f32::from_be_bytes(content[4 * i..4 * i + 4].try_into().expect("4 bytes")) as f64;
    let mut rotation = [[0.0; 3]; 3];
    for c in 0..3 {
        for r in 0..3 {
            rotation[r][c] = v(3 * c + r);
        }
    }
    Ok(Pose { rotation, translation_mm: [v(9), v(10), v(11)] })
}

/// STATUS codes of the protocol that tandem sends.
pub mod status_code {
    pub const OK: u16 = 1;
    pub const UNKNOWN_ERROR: u16 = 2;
    /// The protocol's "panic mode (emergency)": an e-stop.
    pub const PANIC: u16 = 3;
    /// "Device not ready": the arm is not enabled, or has no power.
    pub const NOT_READY: u16 = 13;
    /// "Manual mode (device does not accept commands)".
    pub const MANUAL_MODE: u16 = 14;
    pub const DISABLED: u16 = 15;
    pub const HARDWARE_FAILURE: u16 = 18;
    /// "Exiting / shut down in progress".
    pub const SHUTTING_DOWN: u16 = 19;
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    pub code: u16,
    pub subcode: i64,
    /// At most 20 ASCII characters ("OK", "ESTOP").
    pub error_name: String,
    pub message: String,
}

/// STATUS: code u16, sub-code i64, error name char[20], then the message
/// ending in a zero byte (the OpenIGTLink library writes one).
pub fn status_content(status: &Status) -> Result<Vec<u8>, IgtlError> {
    let name = status.error_name.as_bytes();
    if !status.error_name.is_ascii() || name.len() > 20 {
        return Err(IgtlError::Name(format!("the status name {:?} must be at most 20 ASCII characters", status.error_name)));
    }
    let mut out = Vec::with_capacity(STATUS_HEADER_BYTES + status.message.len() + 1);
    out.extend_from_slice(&status.code.to_be_bytes());
    out.extend_from_slice(&status.subcode.to_be_bytes());
    out.extend_from_slice(name);
    out.resize(STATUS_HEADER_BYTES, 0);
    out.extend_from_slice(status.message.as_bytes());
    out.push(0);
    Ok(out)
}

pub fn read_status(content: &[u8]) -> Result<Status, IgtlError> {
    if content.len() < STATUS_HEADER_BYTES {
        return Err(IgtlError::Malformed(format!("a STATUS of {} bytes has no room for its 30-byte header", content.len())));
    }
    let text = |b: &[u8]| {
        let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
        String::from_utf8_lossy(&b[..end]).into_owned()
    };
    Ok(Status {
        code: u16::from_be_bytes([content[0], content[1]]),
        subcode: i64::from_be_bytes(content[2..10].try_into().expect("8 bytes")),
        error_name: text(&content[10..30]),
        message: text(&content[30..]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn probe_grid() -> ImageGeometry {
        ImageGeometry {
            size: [4, 3, 2],
            directions: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            spacing_mm: [0.3, 0.3, 0.4],
            origin_mm: [-0.45, 2.0, 30.0],
            coordinates: Coordinates::Ras,
        }
    }

    #[test]
    fn an_image_carries_its_centre_not_its_origin() {
        let g = probe_grid();
        let voxels: Vec<f32> = (0..24).map(|v| v as f32 * 0.5).collect();
        let content = image_content(&g, &voxels).unwrap();
        assert_eq!(content.len(), IMAGE_HEADER_BYTES + 4 * 24);
        let p = |i: usize| f32::from_be_bytes(content[i..i + 4].try_into().unwrap());
        assert!((p(48) - 0.0).abs() < 1e-6 && (p(52) - 2.3).abs() < 1e-6 && (p(56) - 30.2).abs() < 1e-5, "P is the centre");
        assert!((p(12) - 0.3).abs() < 1e-7 && (p(40) - 0.0).abs() < 1e-7 && (p(44) - 0.4).abs() < 1e-7, "axes scaled by spacing");
        assert_eq!(&content[2..6], &[1, 10, 2, 1], "one float32 component, little-endian voxels, RAS");
        assert_eq!(f32::from_le_bytes(content[72 + 4 * 5..72 + 4 * 6].try_into().unwrap()), 2.5, "i fastest");
        let (back, back_voxels) = read_image(&content).unwrap();
        assert_eq!(back_voxels, voxels);
        for a in 0..3 {
            assert!((back.origin_mm[a] - g.origin_mm[a]).abs() < 1e-5, "origin {:?}", back.origin_mm);
            assert!((back.spacing_mm[a] - g.spacing_mm[a]).abs() < 1e-6);
        }
    }

    #[test]
    fn ijk_to_frame_puts_the_corner_voxel_at_the_origin_and_steps_by_the_spacing() {
        let mut g = probe_grid();
        // i along depth, k against lateral: any right- or left-handed set.
        g.directions = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]];
        let m = g.ijk_to_frame();
        let at = |ijk: [f64; 3]| -> Vec<f64> { (0..3).map(|r| m[r][0] * ijk[0] + m[r][1] * ijk[1] + m[r][2] * ijk[2] + m[r][3]).collect() };
        assert_eq!(at([0.0, 0.0, 0.0]), g.origin_mm.to_vec());
        let far = at([3.0, 2.0, 1.0]);
        assert!((far[0] - (-0.45 - 0.4)).abs() < 1e-12 && (far[1] - 2.6).abs() < 1e-12 && (far[2] - 30.9).abs() < 1e-12, "{far:?}");
        let c = g.centre_mm();
        let mid = at([1.5, 1.0, 0.5]);
        assert!((0..3).all(|r| (c[r] - mid[r]).abs() < 1e-12));
    }

    #[test]
    fn an_image_whose_voxels_do_not_fill_its_grid_is_refused() {
        assert!(image_content(&probe_grid(), &[0.0; 23]).is_err());
        let mut flat = probe_grid();
        flat.spacing_mm[2] = 0.0;
        assert!(image_content(&flat, &[0.0; 24]).is_err());
    }

    #[test]
    fn a_transform_is_written_column_by_column() {
        let pose = Pose { rotation: [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]], translation_mm: [10.0, 11.0, 12.0] };
        let content = transform_content(&pose);
        let v: Vec<f32> = content.chunks_exact(4).map(|b| f32::from_be_bytes(b.try_into().unwrap())).collect();
        assert_eq!(v, [1.0, 4.0, 7.0, 2.0, 5.0, 8.0, 3.0, 6.0, 9.0, 10.0, 11.0, 12.0]);
        assert_eq!(read_transform(&content).unwrap(), pose);
        assert!(read_transform(&content[..40]).is_err());
    }

    #[test]
    fn a_status_reads_back_with_its_name_and_message() {
        let s = Status { code: status_code::PANIC, subcode: -2, error_name: "ESTOP".into(), message: "e-stop from the console".into() };
        let content = status_content(&s).unwrap();
        assert_eq!(content.len(), 30 + 23 + 1);
        assert_eq!(*content.last().unwrap(), 0, "the message ends in a zero byte");
        assert_eq!(read_status(&content).unwrap(), s);
        assert!(status_content(&Status { error_name: "x".repeat(21), ..s }).is_err());
    }
}

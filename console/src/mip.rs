//! Maximum-intensity projections of a tracking volume, as the page draws
//! them: three grey images, log-compressed to a fixed dynamic range below
//! the volume's brightest voxel (how an ultrasound display shows echoes).

use serde::Serialize;

/// One projection, row by row from the top left, `width` x `height` bytes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Projection {
    /// What runs left to right and top to bottom ("x", "z").
    pub across: &'static str,
    pub down: &'static str,
    pub width: usize,
    pub height: usize,
    /// Pixel size along `across` and `down`, mm.
    pub pixel_mm: [f64; 2],
    pub pixels: Vec<u8>,
}

/// The three projections of a volume laid out z fastest (index
/// `z + nz * (y + ny * x)`, tandem's layout): along depth (x across, y
/// down: the C-plane), along elevation (x across, z down: the B-mode
/// view) and along lateral (y across, z down).
pub fn projections(data: &[f32], dims: [usize; 3], spacing_mm: [f64; 3], dynamic_range_db: f64) -> [Projection; 3] {
    let [nx, ny, nz] = dims;
    assert_eq!(data.len(), nx * ny * nz, "the data fill the grid");
    let mut along_z = vec![0f32; nx * ny];
    let mut along_y = vec![0f32; nx * nz];
    let mut along_x = vec![0f32; ny * nz];
    for x in 0..nx {
        for y in 0..ny {
            let column = &data[nz * (y + ny * x)..nz * (y + ny * x + 1)];
            for (z, &v) in column.iter().enumerate() {
                let v = v.abs();
                along_z[y * nx + x] = along_z[y * nx + x].max(v);
                along_y[z * nx + x] = along_y[z * nx + x].max(v);
                along_x[z * ny + y] = along_x[z * ny + y].max(v);
            }
        }
    }
    let peak = along_z.iter().copied().fold(0f32, f32::max);
    let grey = |values: Vec<f32>| values.into_iter().map(|v| to_grey(v, peak, dynamic_range_db)).collect();
    [
        Projection { across: "x", down: "y", width: nx, height: ny, pixel_mm: [spacing_mm[0], spacing_mm[1]], pixels: grey(along_z) },
        Projection { across: "x", down: "z", width: nx, height: nz, pixel_mm: [spacing_mm[0], spacing_mm[2]], pixels: grey(along_y) },
        Projection { across: "y", down: "z", width: ny, height: nz, pixel_mm: [spacing_mm[1], spacing_mm[2]], pixels: grey(along_x) },
    ]
}

/// 255 at the peak, 0 at `range_db` below it or lower.
fn to_grey(v: f32, peak: f32, range_db: f64) -> u8 {
    if !(peak > 0.0) || !(v > 0.0) {
        return 0;
    }
    let db = 20.0 * (v as f64 / peak as f64).log10();
    (255.0 * (1.0 + db / range_db)).clamp(0.0, 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bright_voxel_shows_at_its_place_in_each_projection() {
        let dims = [5, 4, 3];
        let mut data = vec![1e-3f32; 60];
        let (x, y, z) = (3, 1, 2);
        data[z + 3 * (y + 4 * x)] = -2.0; // the magnitude is what shows
        let [top, front, side] = projections(&data, dims, [0.3, 0.3, 0.4], 40.0);
        assert_eq!((top.width, top.height, front.width, front.height, side.width, side.height), (5, 4, 5, 3, 4, 3));
        assert_eq!(top.pixels[y * 5 + x], 255);
        assert_eq!(front.pixels[z * 5 + x], 255);
        assert_eq!(side.pixels[z * 4 + y], 255);
        assert_eq!(top.pixels.iter().filter(|&&p| p == 255).count(), 1);
        assert!(top.pixels.iter().all(|&p| p == 255 || p == 0), "66 dB down is below a 40 dB range");
        assert_eq!(front.pixel_mm, [0.3, 0.4]);
    }

    #[test]
    fn the_grey_scale_is_log_compressed_below_the_peak() {
        assert_eq!(to_grey(1.0, 1.0, 40.0), 255);
        assert_eq!(to_grey(0.1, 1.0, 40.0), 128, "-20 dB is half way down a 40 dB range");
        assert_eq!(to_grey(0.001, 1.0, 40.0), 0);
        assert_eq!(to_grey(1.0, 0.0, 40.0), 0, "an empty volume is black");
        assert_eq!(to_grey(f32::NAN, 1.0, 40.0), 0);
    }
}

//! Probe layouts as data: element centres and sizes.

use wire::config::Probe as ProbeConfig;
use wire::sequence::ProbeGeometry;

/// A full `columns x rows` matrix at `pitch_mm`, centred on the probe axis,
/// elements numbered row by row (x fastest).
pub fn matrix(cfg: &ProbeConfig) -> ProbeGeometry {
    let (nx, ny) = (cfg.columns as usize, cfg.rows as usize);
    let mut positions = Vec::with_capacity(nx * ny);
    for iy in 0..ny {
        for ix in 0..nx {
            let x = (ix as f64 - 0.5 * (nx as f64 - 1.0)) * cfg.pitch_mm;
            let y = (iy as f64 - 0.5 * (ny as f64 - 1.0)) * cfg.pitch_mm;
            positions.push([x as f32, y as f32, 0.0]);
        }
    }
    let size = (cfg.pitch_mm * cfg.fill_factor) as f32;
    ProbeGeometry {
        name: format!("matrix-{nx}x{ny}"),
        element_positions_mm: positions,
        element_size_mm: [size, size],
        centre_frequency_hz: cfg.centre_frequency_mhz * 1e6,
        fractional_bandwidth: cfg.fractional_bandwidth,
    }
}

/// Lateral and elevational extent of the aperture (outer element edges), mm.
pub fn aperture_mm(p: &ProbeGeometry) -> [f64; 2] {
    let mut lo = [f64::MAX; 2];
    let mut hi = [f64::MIN; 2];
    for e in &p.element_positions_mm {
        for a in 0..2 {
            lo[a] = lo[a].min(e[a] as f64);
            hi[a] = hi[a].max(e[a] as f64);
        }
    }
    [hi[0] - lo[0] + p.element_size_mm[0] as f64, hi[1] - lo[1] + p.element_size_mm[1] as f64]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_matrix_is_32_by_32_at_0_3_mm() {
        let p = matrix(&ProbeConfig::default());
        assert_eq!(p.element_positions_mm.len(), 1024);
        let [w, h] = aperture_mm(&p);
        assert!((w - (31.0 * 0.3 + 0.27)).abs() < 1e-5 && (h - w).abs() < 1e-9);
        let cx: f32 = p.element_positions_mm.iter().map(|e| e[0]).sum::<f32>() / 1024.0;
        assert!(cx.abs() < 1e-5);
        assert!((p.element_positions_mm[1][0] - p.element_positions_mm[0][0] - 0.3).abs() < 1e-6);
    }
}

//! Probes as data: element centres and sizes, the multiplexer's
//! sub-apertures and the two interleaved halves of amplitude modulation.
//!
//! The presets are built here; any other matrix probe is a file
//! ([`ProbeFile`], TOML or JSON), checked field by field before use.

use serde::Deserialize;
use wire::config::{Probe as ProbeConfig, ProbePreset};
use wire::sequence::ProbeGeometry;

/// Rows of the Vermon 1024 matrix that carry no elements: the 35 rows are
/// four blocks of eight, one per multiplexer setting, with a blank row
/// between blocks.
pub const VERMON_BLANK_ROWS: [usize; 3] = [8, 17, 26];

/// A probe and how the scanner reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeLayout {
    pub geometry: ProbeGeometry,
    /// Elements each multiplexer setting connects to the channels, in
    /// channel order.
    pub sub_apertures: Vec<Vec<u32>>,
    /// Whether each element belongs to amplitude-modulation half A (the
    /// rest are half B).
    pub half_a: Vec<bool>,
}

/// A probe file: every field but the multiplexing and the halves is needed.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeFile {
    pub name: String,
    pub centre_frequency_mhz: f64,
    pub fractional_bandwidth: f64,
    /// Element size, lateral x elevational, mm.
    pub element_size_mm: [f64; 2],
    /// Element centres on the probe face (z = 0), mm.
    pub element_positions_mm: Vec<[f64; 3]>,
    /// Element indices each multiplexer setting reads. Default: consecutive
    /// blocks of `scanner.channels` elements.
    #[serde(default)]
    pub sub_apertures: Option<Vec<Vec<u32>>>,
    /// Elements of amplitude-modulation half A. Default: a checkerboard.
    #[serde(default)]
    pub half_a: Option<Vec<u32>>,
}

/// Why a probe cannot be used; `field` names what to fix.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ProbeError {
    #[error("probe file {path}: {why}")]
    File { path: String, why: String },
    #[error("probe {field}: {why}")]
    Invalid { field: String, why: String },
}

fn invalid(field: impl Into<String>, why: impl Into<String>) -> ProbeError {
    ProbeError::Invalid { field: field.into(), why: why.into() }
}

/// The probe the pipeline names: its file if set, else its preset; read
/// through `channels` scanner channels.
pub fn layout(cfg: &ProbeConfig, channels: u32) -> Result<ProbeLayout, ProbeError> {
    let file = if !cfg.file.is_empty() {
        read_file(&cfg.file)?
    } else {
        match cfg.preset {
            ProbePreset::Vermon1024 => lattice_file(cfg, 32, 35, 0.3, &VERMON_BLANK_ROWS, "vermon-1024"),
            ProbePreset::Matrix => {
                lattice_file(cfg, cfg.columns as usize, cfg.rows as usize, cfg.pitch_mm, &[], &format!("matrix-{}x{}", cfg.columns, cfg.rows))
            }
        }
    };
    from_file(file, channels)
}

/// Reads a probe file, TOML or JSON by its extension.
pub fn read_file(path: &str) -> Result<ProbeFile, ProbeError> {
    crate::read_toml_or_json(path).map_err(|why| ProbeError::File { path: path.into(), why })
}

/// A `columns x rows` lattice centred on the probe axis with some rows
/// blank, elements numbered row by row (x fastest).
fn lattice_file(cfg: &ProbeConfig, columns: usize, rows: usize, pitch_mm: f64, blank_rows: &[usize], name: &str) -> ProbeFile {
    let mut positions = Vec::with_capacity(columns * rows);
    for iy in (0..rows).filter(|r| !blank_rows.contains(r)) {
        for ix in 0..columns {
            let x = (ix as f64 - 0.5 * (columns as f64 - 1.0)) * pitch_mm;
            let y = (iy as f64 - 0.5 * (rows as f64 - 1.0)) * pitch_mm;
            positions.push([x, y, 0.0]);
        }
    }
    let size = pitch_mm * cfg.fill_factor;
    ProbeFile {
        name: name.into(),
        centre_frequency_mhz: cfg.centre_frequency_mhz,
        fractional_bandwidth: cfg.fractional_bandwidth,
        element_size_mm: [size, size],
        element_positions_mm: positions,
        sub_apertures: None,
        half_a: None,
    }
}

/// Checks a probe and fills in its default multiplexing and halves.
pub fn from_file(f: ProbeFile, channels: u32) -> Result<ProbeLayout, ProbeError> {
    let n = f.element_positions_mm.len();
    if n == 0 {
        return Err(invalid("element_positions_mm", "no elements"));
    }
    if !(f.centre_frequency_mhz.is_finite() && (0.5..=50.0).contains(&f.centre_frequency_mhz)) {
        return Err(invalid("centre_frequency_mhz", format!("{} is not a frequency in [0.5, 50] MHz", f.centre_frequency_mhz)));
    }
    if !(f.fractional_bandwidth.is_finite() && (0.1..=1.5).contains(&f.fractional_bandwidth)) {
        return Err(invalid("fractional_bandwidth", format!("{} is not in [0.1, 1.5]", f.fractional_bandwidth)));
    }
    let [sx, sy] = f.element_size_mm;
    if !(sx.is_finite() && sy.is_finite() && sx > 0.0 && sy > 0.0 && sx <= 10.0 && sy <= 10.0) {
        return Err(invalid("element_size_mm", format!("{:?} is not a size in (0, 10] mm on both axes", f.element_size_mm)));
    }
    for (i, p) in f.element_positions_mm.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(invalid(format!("element_positions_mm[{i}]"), format!("{p:?} is not finite")));
        }
        if p[2].abs() > 1e-9 {
            return Err(invalid(format!("element_positions_mm[{i}]"), format!("z = {} mm: elements lie on the probe face, z = 0", p[2])));
        }
    }
    // Two elements closer than one element size on both axes overlap. Sorted
    // by x, only neighbours within sx need comparing.
    let mut by_x: Vec<usize> = (0..n).collect();
    by_x.sort_by(|&a, &b| f.element_positions_mm[a][0].total_cmp(&f.element_positions_mm[b][0]));
    for (k, &i) in by_x.iter().enumerate() {
        let p = f.element_positions_mm[i];
        for &j in &by_x[k + 1..] {
            let q = f.element_positions_mm[j];
            if q[0] - p[0] >= sx - 1e-9 {
                break;
            }
            if (q[1] - p[1]).abs() < sy - 1e-9 {
                let (a, b) = (i.min(j), i.max(j));
                return Err(invalid(
                    format!("element_positions_mm[{a}] and [{b}]"),
                    format!(
                        "the elements overlap: centres {:?} and {:?} are closer than the element size {:?} mm",
                        f.element_positions_mm[a], f.element_positions_mm[b], f.element_size_mm
                    ),
                ));
            }
        }
    }

    let sub_apertures = match f.sub_apertures {
        Some(s) => s,
        None => (0..n as u32).collect::<Vec<_>>().chunks(channels.max(1) as usize).map(|c| c.to_vec()).collect(),
    };
    let mut read_by = vec![None; n];
    for (k, sub) in sub_apertures.iter().enumerate() {
        if sub.is_empty() {
            return Err(invalid(format!("sub_apertures[{k}]"), "reads no element"));
        }
        if sub.len() > channels as usize {
            return Err(invalid(
                format!("sub_apertures[{k}]"),
                format!("reads {} elements; the scanner has {channels} channels (scanner.channels)", sub.len()),
            ));
        }
        for &e in sub {
            let slot =
                read_by.get_mut(e as usize).ok_or_else(|| invalid(format!("sub_apertures[{k}]"), format!("element {e} does not exist (the probe has {n})")))?;
            if let Some(other) = *slot {
                return Err(invalid("sub_apertures", format!("element {e} is read in sub-apertures {other} and {k}: each element must be read once")));
            }
            *slot = Some(k);
        }
    }
    if let Some(e) = read_by.iter().position(Option::is_none) {
        return Err(invalid("sub_apertures", format!("element {e} is in no sub-aperture: the channel map must cover every element")));
    }

    let half_a = match f.half_a {
        Some(list) => {
            let mut half = vec![false; n];
            for &e in &list {
                *half.get_mut(e as usize).ok_or_else(|| invalid("half_a", format!("element {e} does not exist (the probe has {n})")))? = true;
            }
            half
        }
        None => checkerboard(&f.element_positions_mm),
    };
    let count_a = half_a.iter().filter(|&&a| a).count();
    if count_a == 0 || count_a == n {
        return Err(invalid("half_a", format!("{count_a} of {n} elements: both halves need elements")));
    }

    let geometry = ProbeGeometry {
        name: f.name,
        element_positions_mm: f.element_positions_mm.iter().map(|p| p.map(|v| v as f32)).collect(),
        element_size_mm: [sx as f32, sy as f32],
        centre_frequency_hz: f.centre_frequency_mhz * 1e6,
        fractional_bandwidth: f.fractional_bandwidth,
    };
    Ok(ProbeLayout { geometry, sub_apertures, half_a })
}

/// Half A of an interleaved checkerboard: elements whose column rank plus
/// row rank is even, so each half fills the whole aperture.
fn checkerboard(positions: &[[f64; 3]]) -> Vec<bool> {
    let rank = |axis: usize| {
        let mut v: Vec<f64> = positions.iter().map(|p| p[axis]).collect();
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
        move |x: f64| v.partition_point(|&u| u < x - 1e-6)
    };
    let (rx, ry) = (rank(0), rank(1));
    positions.iter().map(|p| (rx(p[0]) + ry(p[1])) % 2 == 0).collect()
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

    fn vermon() -> ProbeLayout {
        layout(&ProbeConfig::default(), 256).unwrap()
    }

    #[test]
    fn vermon_1024_is_four_blocks_of_32_by_8_with_blank_rows_between() {
        let p = vermon();
        let g = &p.geometry;
        assert_eq!(g.element_positions_mm.len(), 1024);
        let [w, h] = aperture_mm(g);
        assert!((w - (31.0 * 0.3 + 0.27)).abs() < 1e-5, "{w}");
        assert!((h - (34.0 * 0.3 + 0.27)).abs() < 1e-5, "{h}");
        // Centred, and no element sits on a blank row.
        let cy: f32 = g.element_positions_mm.iter().map(|e| e[1]).sum::<f32>() / 1024.0;
        assert!(cy.abs() < 1e-4);
        for row in VERMON_BLANK_ROWS {
            let y = (row as f32 - 17.0) * 0.3;
            assert!(g.element_positions_mm.iter().all(|e| (e[1] - y).abs() > 0.1));
        }
        // Each multiplexer setting reads one block of 8 rows on 256 channels.
        assert_eq!(p.sub_apertures.len(), 4);
        for sub in &p.sub_apertures {
            assert_eq!(sub.len(), 256);
            let ys: std::collections::BTreeSet<i32> = sub.iter().map(|&e| (g.element_positions_mm[e as usize][1] * 100.0).round() as i32).collect();
            assert_eq!(ys.len(), 8);
            assert!(ys.iter().zip(ys.iter().skip(1)).all(|(a, b)| b - a == 30), "contiguous rows: {ys:?}");
        }
        // The halves interleave: 512 each, neighbours in opposite halves.
        assert_eq!(p.half_a.iter().filter(|&&a| a).count(), 512);
        assert_ne!(p.half_a[0], p.half_a[1]);
        assert_ne!(p.half_a[0], p.half_a[32]);
    }

    #[test]
    fn a_probe_file_is_read_and_its_faults_name_the_field() {
        let dir = std::env::temp_dir().join(format!("tandem-probe-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("p.toml");
        std::fs::write(&good, "name = \"two\"\ncentre_frequency_mhz = 5.0\nfractional_bandwidth = 0.6\nelement_size_mm = [0.2, 0.2]\nelement_positions_mm = [[-0.15, 0, 0], [0.15, 0, 0]]\n").unwrap();
        let cfg = ProbeConfig { file: good.display().to_string(), ..ProbeConfig::default() };
        let p = layout(&cfg, 256).unwrap();
        assert_eq!(p.geometry.element_positions_mm.len(), 2);
        assert_eq!(p.sub_apertures, vec![vec![0, 1]]);
        assert_eq!(p.half_a, vec![true, false]);
        let json = dir.join("p.json");
        std::fs::write(&json, r#"{"name": "j", "centre_frequency_mhz": 5, "fractional_bandwidth": 0.6, "element_size_mm": [0.2, 0.2], "element_positions_mm": [[0, 0, 0], [0.3, 0, 0]], "sub_apertures": [[1], [0]]}"#).unwrap();
        let p = layout(&ProbeConfig { file: json.display().to_string(), ..ProbeConfig::default() }, 1).unwrap();
        assert_eq!(p.sub_apertures, vec![vec![1], vec![0]]);

        let base = read_file(&good.display().to_string()).unwrap();
        let fault = |f: ProbeFile, channels| from_file(f, channels).unwrap_err().to_string();
        let overlap = ProbeFile { element_positions_mm: vec![[0.0, 0.0, 0.0], [0.1, 0.05, 0.0]], ..base.clone() };
        assert!(fault(overlap, 256).contains("element_positions_mm[0] and [1]: the elements overlap"));
        let raised = ProbeFile { element_positions_mm: vec![[0.0, 0.0, 0.0], [0.3, 0.0, 1.0]], ..base.clone() };
        assert!(fault(raised, 256).contains("element_positions_mm[1]: z = 1"));
        let uncovered = ProbeFile { sub_apertures: Some(vec![vec![0]]), ..base.clone() };
        assert!(fault(uncovered, 256).contains("element 1 is in no sub-aperture"));
        let twice = ProbeFile { sub_apertures: Some(vec![vec![0, 1], vec![1]]), ..base.clone() };
        assert!(fault(twice, 256).contains("element 1 is read in sub-apertures 0 and 1"));
        assert_eq!(from_file(base.clone(), 1).unwrap().sub_apertures, vec![vec![0], vec![1]], "default blocks fit the channels");
        let wide = ProbeFile { sub_apertures: Some(vec![vec![0, 1]]), ..base.clone() };
        assert!(fault(wide, 1).contains("sub_apertures[0]: reads 2 elements"));
        let one_half = ProbeFile { half_a: Some(vec![0, 1]), ..base.clone() };
        assert!(fault(one_half, 256).contains("half_a: 2 of 2 elements"));
        let slow = ProbeFile { centre_frequency_mhz: 0.0, ..base };
        assert!(fault(slow, 256).contains("centre_frequency_mhz"));
        std::fs::write(dir.join("bad.toml"), "name = \"x\"\nelement_size_mm = [0.2]\n").unwrap();
        let e = layout(&ProbeConfig { file: dir.join("bad.toml").display().to_string(), ..ProbeConfig::default() }, 256).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("element_size_mm"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

//! PNG figures for reports: line plots (runs, sweeps, residual motion) and
//! grey images (projections of volumes).
//!
//! Rendered with plotters into an RGB buffer and encoded with `png`. The font
//! ships with the crate (DejaVu Sans, `assets/`), so plots render the same on
//! any machine, with no system fonts or fontconfig.

use plotters::prelude::*;
use std::path::Path;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing {0}: {1}")]
    Draw(String, String),
    #[error("writing {0}: {1}")]
    Write(String, String),
}

/// One line (or, with `points`, a scatter) on a plot.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    pub colour: RGBColor,
    /// Draw markers instead of a line.
    pub markers: bool,
}

pub use plotters::style::RGBColor;

/// `c` halfway to white: the same series' second line (a truth beside a
/// measurement).
pub fn lighter(c: RGBColor) -> RGBColor {
    RGBColor(((c.0 as u16 + 255) / 2) as u8, ((c.1 as u16 + 255) / 2) as u8, ((c.2 as u16 + 255) / 2) as u8)
}

pub const COLOURS: [RGBColor; 6] = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(255, 127, 14), RGBColor(148, 103, 189), RGBColor(0, 0, 0)];

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font shipped with the crate.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws `series` into a PNG at `path`.
pub fn line_plot(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<(), PlotError> {
    register_font();
    let (w, h) = (1000u32, 560u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let name = path.display().to_string();
    let fail = |e: String| PlotError::Draw(name.clone(), e);
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
        let all: Vec<(f64, f64)> = series.iter().flat_map(|s| s.points.iter().copied()).filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in &all {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
        if all.is_empty() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        let pad = |lo: f64, hi: f64| {
            let d = (hi - lo).abs().max(1e-9);
            (lo - 0.05 * d, hi + 0.05 * d)
        };
        let (x0, x1) = pad(x0, x1);
        let (y0, y1) = pad(y0.min(0.0), y1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| fail(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| fail(e.to_string()))?;
        for s in series {
            let colour = s.colour;
            let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
            if s.markers {
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                    .map_err(|e| fail(e.to_string()))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| Circle::new((x + 10, y), 4, colour.filled()));
            } else {
                chart
                    .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
                    .map_err(|e| fail(e.to_string()))?
                    .label(s.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| fail(e.to_string()))?;
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    let file = std::fs::File::create(path).map_err(|e| PlotError::Write(name.clone(), e.to_string()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| PlotError::Write(name.clone(), e.to_string()))?;
    writer.write_image_data(&buffer).map_err(|e| PlotError::Write(name, e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_a_png_of_the_stated_size_with_ink_on_it() {
        let dir = std::env::temp_dir().join(format!("tandem-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        let s = Series { name: "sine".into(), points: (0..100).map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin())).collect(), colour: COLOURS[0], markers: false };
        line_plot(&path, "A test plot", "t (s)", "x (mm)", &[s]).unwrap();
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (1000, 560));
        let dark = buf.chunks(3).filter(|p| p.iter().all(|&c| c < 100)).count();
        let blue = buf.chunks(3).filter(|p| p[2] > 150 && p[0] < 80).count();
        assert!(dark > 2000, "text and axes are drawn: {dark}");
        assert!(blue > 500, "the line is drawn: {blue}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

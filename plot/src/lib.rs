//! PNG figures for reports: line plots (runs, sweeps, residual motion) and
//! grey images (projections of volumes); and [`html`], the pages that show
//! them with the figures, readable with a double click (no server, no
//! network: the images are inside the page).
//!
//! Rendered with plotters into an RGB buffer and encoded with `png`. The font
//! ships with the crate (DejaVu Sans, `assets/`), so plots render the same on
//! any machine, with no system fonts or fontconfig.

use plotters::prelude::*;
use std::path::Path;

pub mod html;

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

pub const COLOURS: [RGBColor; 6] =
    [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44), RGBColor(255, 127, 14), RGBColor(148, 103, 189), RGBColor(0, 0, 0)];

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TrueType font shipped with the crate.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Ten colours that stay apart (matplotlib's tab10): one per run of a sweep.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The y axis of a [`line_plot_scaled`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YScale {
    Linear,
    /// Decades: values a hundred times apart both readable (a tracked run's
    /// 0.01 mm beside an untracked one's 10 mm). Points at or below zero are
    /// left out.
    Log,
}

/// Draws `series` into a PNG at `path`.
pub fn line_plot(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> Result<(), PlotError> {
    line_plot_scaled(path, title, x_label, y_label, series, YScale::Linear)
}

/// As [`line_plot`], with the y axis `scale`.
pub fn line_plot_scaled(path: &Path, title: &str, x_label: &str, y_label: &str, series: &[Series], scale: YScale) -> Result<(), PlotError> {
    register_font();
    let (w, h) = (1000u32, 560u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let name = path.display().to_string();
    let fail = |e: String| PlotError::Draw(name.clone(), e);
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
        let shown = |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite() && (scale == YScale::Linear || p.1 > 0.0);
        let all: Vec<(f64, f64)> = series.iter().flat_map(|s| s.points.iter().copied()).filter(shown).collect();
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
        // The two axes are two chart types: one drawing, written once.
        macro_rules! draw {
            ($chart:expr) => {{
                let mut chart = $chart.map_err(|e| fail(e.to_string()))?;
                chart.configure_mesh().x_desc(x_label).y_desc(y_label).label_style(("sans-serif", 14)).draw().map_err(|e| fail(e.to_string()))?;
                for s in series {
                    let colour = s.colour;
                    let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(shown).collect();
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
            }};
        }
        match scale {
            YScale::Linear => {
                let (y0, y1) = pad(y0.min(0.0), y1);
                draw!(
                    ChartBuilder::on(&root)
                        .caption(title, ("sans-serif", 22))
                        .margin(14)
                        .x_label_area_size(44)
                        .y_label_area_size(64)
                        .build_cartesian_2d(x0..x1, y0..y1)
                );
            }
            YScale::Log => {
                // Half a decade of room each side.
                let (y0, y1) = if all.is_empty() { (0.01, 1.0) } else { (y0 / 3.0, y1 * 3.0) };
                draw!(
                    ChartBuilder::on(&root)
                        .caption(title, ("sans-serif", 22))
                        .margin(14)
                        .x_label_area_size(44)
                        .y_label_area_size(64)
                        .build_cartesian_2d(x0..x1, (y0..y1).log_scale())
                );
            }
        }
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    write_png(path, w, h, &buffer)
}

/// Encodes an RGB buffer of `w` x `h` as a PNG at `path`.
fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<(), PlotError> {
    let name = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|e| PlotError::Write(name.clone(), e.to_string()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| PlotError::Write(name.clone(), e.to_string()))?;
    writer.write_image_data(rgb).map_err(|e| PlotError::Write(name, e.to_string()))
}

/// A grey image: `levels` row after row (`width` each), 0 black, 255 white.
pub struct Panel {
    pub caption: String,
    pub width: usize,
    pub height: usize,
    pub levels: Vec<u8>,
}

/// Draws `panels` side by side, each enlarged by the same whole factor
/// (pixels stay square and sharp) and captioned, into a PNG at `path`.
pub fn image_panels(path: &Path, title: &str, panels: &[Panel]) -> Result<(), PlotError> {
    register_font();
    let name = path.display().to_string();
    let fail = |e: String| PlotError::Draw(name.clone(), e);
    if panels.is_empty() || panels.iter().any(|p| p.width == 0 || p.height == 0 || p.levels.len() != p.width * p.height) {
        return Err(fail("each panel needs width x height levels".into()));
    }
    let tallest = panels.iter().map(|p| p.height).max().expect("not empty");
    let widest = panels.iter().map(|p| p.width).max().expect("not empty");
    // About 360 pixels tall, and no panel wider than 900.
    let scale = (360 / tallest).clamp(1, (900 / widest).max(1));
    let (gap, head, foot) = (16usize, 40usize, 28usize);
    let w = gap + panels.iter().map(|p| p.width * scale + gap).sum::<usize>();
    let h = head + tallest * scale + foot;
    let mut buffer = vec![255u8; w * h * 3];
    let mut x0 = gap;
    for p in panels {
        for y in 0..p.height * scale {
            for x in 0..p.width * scale {
                let v = p.levels[(y / scale) * p.width + x / scale];
                let at = ((head + y) * w + x0 + x) * 3;
                buffer[at..at + 3].fill(v);
            }
        }
        x0 += p.width * scale + gap;
    }
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w as u32, h as u32)).into_drawing_area();
        root.draw_text(title, &("sans-serif", 20).into_font().color(&BLACK), (gap as i32, 8)).map_err(|e| fail(e.to_string()))?;
        let mut x0 = gap;
        for p in panels {
            root.draw_text(&p.caption, &("sans-serif", 14).into_font().color(&BLACK), (x0 as i32, (head + tallest * scale + 6) as i32))
                .map_err(|e| fail(e.to_string()))?;
            x0 += p.width * scale + gap;
        }
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    write_png(path, w as u32, h as u32, &buffer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_a_png_of_the_stated_size_with_ink_on_it() {
        let dir = std::env::temp_dir().join(format!("tandem-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        let s =
            Series { name: "sine".into(), points: (0..100).map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin())).collect(), colour: COLOURS[0], markers: false };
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

    /// The rows of a drawn plot that hold `colour`.
    fn rows_holding(path: &Path, colour: RGBColor) -> Vec<usize> {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        let w = info.width as usize;
        let mut rows: Vec<usize> =
            buf.chunks(3).enumerate().filter(|(_, p)| p[0] == colour.0 && p[1] == colour.1 && p[2] == colour.2).map(|(i, _)| i / w).collect();
        rows.dedup();
        rows
    }

    #[test]
    fn on_a_log_axis_values_near_zero_stay_apart_where_a_linear_axis_merges_them() {
        let dir = std::env::temp_dir().join(format!("tandem-plot-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b, c) = (PALETTE[2], PALETTE[3], PALETTE[4]);
        let series = [
            Series { name: "tracked, slow".into(), points: vec![(1.0, 0.01)], colour: a, markers: true },
            Series { name: "tracked, fast".into(), points: vec![(2.0, 0.02)], colour: b, markers: true },
            Series { name: "untracked".into(), points: vec![(1.0, 5.0), (2.0, 10.0), (3.0, 0.0)], colour: c, markers: true },
        ];
        let (lin, log) = (dir.join("lin.png"), dir.join("log.png"));
        line_plot(&lin, "linear", "x", "y", &series).unwrap();
        line_plot_scaled(&log, "log", "x", "y", &series, YScale::Log).unwrap();
        // The lowest row of each colour is its data point (the legend's
        // markers are above): 0.01 and 0.02 mm, twice apart.
        let apart = |p: &Path| rows_holding(p, a).into_iter().max().unwrap() as i64 - rows_holding(p, b).into_iter().max().unwrap() as i64;
        assert!(apart(&lin).abs() <= 2, "linear: {} px", apart(&lin));
        assert!(apart(&log) > 20, "log: {} px", apart(&log));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn panels_are_enlarged_by_a_whole_factor_side_by_side() {
        let dir = std::env::temp_dir().join(format!("tandem-panels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("p.png");
        // 30 x 20 and 10 x 40, a white pixel at the first one's top left.
        let mut a = vec![0u8; 600];
        a[0] = 255;
        let panels =
            [Panel { caption: "a".into(), width: 30, height: 20, levels: a }, Panel { caption: "b".into(), width: 10, height: 40, levels: vec![128; 400] }];
        image_panels(&path, "two", &panels).unwrap();
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        // 360 / 40 = 9 times: 16 + 270 + 16 + 90 + 16 wide, 40 + 360 + 28 tall.
        assert_eq!((info.width, info.height), (408, 428));
        let px = |x: usize, y: usize| buf[(y * 408 + x) * 3];
        assert_eq!((px(16, 40), px(24, 48), px(25, 40), px(16 + 270 + 16 + 5, 40 + 300)), (255, 255, 0, 128));
        assert!(image_panels(&path, "bad", &[Panel { caption: String::new(), width: 3, height: 3, levels: vec![0; 8] }]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

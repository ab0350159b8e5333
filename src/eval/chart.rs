//! Line-and-point charts of measured data, drawn as PNG and SVG with plotters. A chart is a
//! plain serde struct (so benchmark drivers can write one as JSON and `mesh2nerf chart` draws
//! it); several charts side by side make one figure.

use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::drawing::DrawingAreaErrorKind;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: cannot write")]
    Write {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("chart {title:?}: {message}")]
    Data { title: String, message: String },
    #[error("chart {title:?}")]
    Axis {
        title: String,
        #[source]
        source: AxisError,
    },
    #[error("chart {title:?}: cannot draw")]
    Draw {
        title: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// An axis that cannot be drawn.
#[derive(Debug, thiserror::Error)]
pub enum AxisError {
    #[error("no finite {axis} values")]
    NoValues { axis: &'static str },
    #[error(
        "the {axis} values span {lo:e} to {hi:e}, more than an axis can show (its padded range is not a finite float)"
    )]
    Span { axis: &'static str, lo: f64, hi: f64 },
}

/// A figure: panels laid out in one row.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Figure {
    pub title: String,
    pub panels: Vec<Chart>,
    /// Where the data came from (printed under the title), e.g. the command that measured it.
    #[serde(default)]
    pub caption: Option<String>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    #[serde(default)]
    pub log_x: bool,
    #[serde(default)]
    pub log_y: bool,
    pub series: Vec<Series>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Series {
    pub name: String,
    /// (x, y) points, drawn in order and joined unless `points_only`.
    pub points: Vec<[f64; 2]>,
    /// Optional labels drawn beside the points (e.g. BVH preset names).
    #[serde(default)]
    pub labels: Vec<String>,
    #[serde(default)]
    pub points_only: bool,
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

/// Registers a TrueType font for bitmap text (SVG needs none): `$MESH2NERF_FONT`, else DejaVu Sans.
fn register_font() -> Result<(), ChartError> {
    static DONE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let path = std::env::var("MESH2NERF_FONT")
            .unwrap_or_else(|_| "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf".into());
        let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e} (set MESH2NERF_FONT to a .ttf file)"))?;
        plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
            .map_err(|_| format!("{path}: not a usable TrueType font"))
    })
    .clone()
    .map_err(|message| ChartError::Io {
        path: PathBuf::from("font"),
        message,
    })
}

/// The axis range for `values` (finite ones, positive ones on a log axis), padded. An axis whose
/// extent is not a finite float is refused: points at ±1e308 made the padding infinite, and
/// plotters then looped forever laying out ticks.
fn range(values: impl Iterator<Item = f64>, log: bool, axis: &'static str) -> Result<(f64, f64), AxisError> {
    let v: Vec<f64> = values.filter(|x| x.is_finite() && (!log || *x > 0.0)).collect();
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    if !lo.is_finite() {
        return Err(AxisError::NoValues { axis });
    }
    let (a, b) = if log {
        (lo / 1.5, hi * 1.5)
    } else {
        let pad = ((hi - lo) * 0.08).max(hi.abs() * 0.05).max(1e-12);
        ((lo - pad).min(if lo >= 0.0 { 0.0 } else { lo - pad }), hi + pad)
    };
    if !(a.is_finite() && b.is_finite() && (b - a).is_finite() && a < b && (!log || a > 0.0)) {
        return Err(AxisError::Span { axis, lo, hi });
    }
    Ok((a, b))
}

/// Tick labels that stay readable from 1e-6 to 1e6.
/// A log axis's label: only at 1, 2 and 5 times a power of ten (plotters puts a key point at
/// every integer multiple, whose labels overlap within a decade).
fn log_tick(v: f64) -> String {
    let mantissa = v / 10f64.powf(v.abs().log10().floor());
    if [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-6) {
        tick(v)
    } else {
        String::new()
    }
}

fn tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if !(1e-2..1e5).contains(&a) {
        format!("{v:.1e}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{:.3}", v)
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    }
}

fn draw_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, c: &Chart) -> Result<(), ChartError>
where
    DB::ErrorType: 'static,
{
    let axis = |source| ChartError::Axis {
        title: c.title.clone(),
        source,
    };
    let draw = |e: DrawingAreaErrorKind<DB::ErrorType>| ChartError::Draw {
        title: c.title.clone(),
        source: Box::new(e),
    };
    let xs = c.series.iter().flat_map(|s| s.points.iter().map(|p| p[0]));
    let ys = c.series.iter().flat_map(|s| s.points.iter().map(|p| p[1]));
    let (x0, x1) = range(xs, c.log_x, "x").map_err(axis)?;
    let (y0, y1) = range(ys, c.log_y, "y").map_err(axis)?;
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(&c.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70);
    macro_rules! body {
        ($chart:expr) => {{
            let mut chart = $chart.map_err(draw)?;
            chart
                .configure_mesh()
                .x_desc(&c.x_label)
                .y_desc(&c.y_label)
                .x_label_formatter(&|v| if c.log_x { log_tick(*v) } else { tick(*v) })
                .y_label_formatter(&|v| if c.log_y { log_tick(*v) } else { tick(*v) })
                .label_style(("sans-serif", 12))
                .draw()
                .map_err(draw)?;
            for (i, s) in c.series.iter().enumerate() {
                let color = COLORS[i % COLORS.len()];
                let pts: Vec<(f64, f64)> = s.points.iter().map(|p| (p[0], p[1])).collect();
                if !s.points_only {
                    chart
                        .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                        .map_err(draw)?;
                }
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
                    .map_err(draw)?
                    .label(&s.name)
                    .legend(move |(x, y)| Circle::new((x + 10, y), 4, color.filled()));
                for (p, label) in pts.iter().zip(&s.labels) {
                    chart
                        .draw_series(std::iter::once(Text::new(
                            label.clone(),
                            *p,
                            ("sans-serif", 11).into_font().color(&color),
                        )))
                        .map_err(draw)?;
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 12))
                .draw()
                .map_err(draw)?;
        }};
    }
    match (c.log_x, c.log_y) {
        (false, false) => body!(builder.build_cartesian_2d(x0..x1, y0..y1)),
        (true, false) => body!(builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)),
        (false, true) => body!(builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())),
        (true, true) => body!(builder.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())),
    }
    Ok(())
}

fn draw_figure<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, f: &Figure) -> Result<(), ChartError>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| ChartError::Draw {
        title: f.title.clone(),
        source: Box::new(e),
    };
    root.fill(&WHITE).map_err(err)?;
    let (top, body) = root.split_vertically(if f.caption.is_some() { 56 } else { 36 });
    top.draw(&Text::new(f.title.clone(), (12, 8), ("sans-serif", 20)))
        .map_err(err)?;
    if let Some(c) = &f.caption {
        top.draw(&Text::new(
            c.clone(),
            (12, 34),
            ("sans-serif", 12).into_font().color(&RGBColor(90, 90, 90)),
        ))
        .map_err(err)?;
    }
    let panels = body.split_evenly((1, f.panels.len().max(1)));
    for (area, c) in panels.iter().zip(&f.panels) {
        draw_panel(area, c)?;
    }
    root.present().map_err(err)
}

/// Draws `figure` to `<stem>.svg` and `<stem>.png` (about 560 px per panel).
pub fn draw(figure: &Figure, stem: &Path) -> Result<(PathBuf, PathBuf), ChartError> {
    if figure.panels.is_empty() {
        return Err(ChartError::Data {
            title: figure.title.clone(),
            message: "no panels".into(),
        });
    }
    register_font()?;
    let size = (560 * figure.panels.len() as u32, 460);
    let svg = stem.with_extension("svg");
    let png = stem.with_extension("png");
    draw_figure(SVGBackend::new(&svg, size).into_drawing_area(), figure)?;
    let mut buf = vec![0u8; (size.0 * size.1 * 3) as usize];
    draw_figure(BitMapBackend::with_buffer(&mut buf, size).into_drawing_area(), figure)?;
    let img = image::RgbImage::from_raw(size.0, size.1, buf).expect("buffer matches the size");
    img.save(&png).map_err(|source| ChartError::Write {
        path: png.clone(),
        source,
    })?;
    Ok((svg, png))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_axes_label_only_1_2_5() {
        let labels: Vec<String> = [100.0, 200.0, 300.0, 500.0, 600.0, 1000.0, 0.05, 0.07]
            .iter()
            .map(|&v| log_tick(v))
            .collect();
        assert_eq!(labels, ["100", "200", "", "500", "", "1000", "0.05", ""]);
    }

    fn mesh2nerf_chain(e: &ChartError) -> String {
        crate::error::chain(e)
    }

    #[test]
    fn axes_that_no_float_can_span_are_refused_not_drawn_forever() {
        for (points, log) in [
            (vec![[0.0, -1e308], [1.0, 1e308]], false),
            (vec![[0.0, 1.7e308], [1.0, 1.79e308]], false),
            (vec![[0.0, 1e300], [1.0, 1.5e308]], true),
        ] {
            let c = Chart {
                title: "huge".into(),
                x_label: "x".into(),
                y_label: "y".into(),
                log_x: false,
                log_y: log,
                series: vec![Series {
                    name: "s".into(),
                    points,
                    labels: vec![],
                    points_only: false,
                }],
            };
            let f = Figure {
                title: "f".into(),
                caption: None,
                panels: vec![c],
            };
            let dir = tempfile::tempdir().unwrap();
            let e = mesh2nerf_chain(&draw(&f, &dir.path().join("chart")).unwrap_err());
            assert!(e.contains("huge") && e.contains("y values span"), "{e}");
        }
        // Large but drawable values still draw.
        assert!(range([1e300, 2e300].into_iter(), false, "y").is_ok());
    }

    #[test]
    fn draws_png_and_svg_with_log_axes() {
        let dir = tempfile::tempdir().unwrap();
        let f = Figure {
            title: "test".into(),
            caption: Some("measured by a test".into()),
            panels: vec![
                Chart {
                    title: "a".into(),
                    x_label: "x".into(),
                    y_label: "y".into(),
                    log_x: true,
                    log_y: false,
                    series: vec![Series {
                        name: "s".into(),
                        points: vec![[1.0, 2.0], [10.0, 3.0]],
                        labels: vec!["p".into(), "q".into()],
                        points_only: false,
                    }],
                },
                Chart {
                    title: "b".into(),
                    x_label: "x".into(),
                    y_label: "y".into(),
                    log_x: false,
                    log_y: true,
                    series: vec![Series {
                        name: "t".into(),
                        points: vec![[0.0, 1e-5], [1.0, 1e-3]],
                        labels: vec![],
                        points_only: true,
                    }],
                },
            ],
        };
        let (svg, png) = draw(&f, &dir.path().join("chart")).unwrap();
        assert!(std::fs::read_to_string(svg).unwrap().contains("<svg"));
        let img = image::open(png).unwrap();
        assert_eq!((img.width(), img.height()), (1120, 460));
    }
}

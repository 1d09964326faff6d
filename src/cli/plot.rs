//! Plots (PNG) drawn with the embedded font: the calibrations' residual maps, and the pieces
//! the simulator's plots are made of.

use anyhow::anyhow;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// The size of every plot, px.
pub const SIZE: (u32, u32) = (1200, 800);

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the embedded font as plotters' "sans-serif".
pub fn register_font() -> anyhow::Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow!("the embedded plot font is unreadable"))
}

/// A drawing error of `path` as an error that names the file.
pub fn err<E: std::fmt::Debug>(path: &Path) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow!("cannot draw {}: {e:?}", path.display())
}

/// A drawing area of a PNG.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;
/// A chart with f64 axes on a PNG.
pub type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A white chart on `root` with a caption, axes from `x` and `y`, and their descriptions.
pub fn chart<'a, 'b>(
    root: &'a Area<'b>,
    path: &Path,
    caption: String,
    x: (f64, f64),
    y: (f64, f64),
    desc: (&str, &str),
) -> anyhow::Result<Chart<'a, 'b>> {
    let e = err(path);
    root.fill(&WHITE).map_err(&e)?;
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 26))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)
        .map_err(&e)?;
    chart
        .configure_mesh()
        .x_desc(desc.0)
        .y_desc(desc.1)
        .draw()
        .map_err(&e)?;
    Ok(chart)
}

/// Draws the legend (if `legend`) and writes the file.
pub fn finish<'a, 'b>(
    root: &'a Area<'b>,
    chart: &mut Chart<'a, 'b>,
    legend: bool,
    path: &Path,
) -> anyhow::Result<PathBuf> {
    let e = err(path);
    if legend {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(&e)?;
    }
    root.present().map_err(&e)?;
    Ok(path.to_path_buf())
}

/// The ranges that hold `points` with `margin`, equal scales on both axes.
pub fn bounds(points: impl Iterator<Item = (f64, f64)>, margin: f64) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in points {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x0 > x1 {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    // Equal scales on both axes, so that the path is not distorted.
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let half = ((x1 - x0).max((y1 - y0) * 1.5) / 2.0 + margin).max(0.1);
    ((cx - half, cx + half), (cy - half / 1.5, cy + half / 1.5))
}

/// A calibration station on a map: its name, its place (m) and its residual (m).
pub type MapStation = (String, (f64, f64), (f64, f64));

/// A map of calibration stations: each station's place with its residual drawn as an arrow,
/// magnified so that the largest is a tenth of the map; the target at `target`.
pub fn residual_map(
    path: &Path,
    title: &str,
    stations: &[MapStation],
    target: (f64, f64),
) -> anyhow::Result<PathBuf> {
    register_font()?;
    let e = err(path);
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    let points = stations.iter().map(|s| s.1).chain(std::iter::once(target));
    let (xr, _) = bounds(points, 0.8);
    let largest = stations
        .iter()
        .map(|s| s.2 .0.hypot(s.2 .1))
        .filter(|v| v.is_finite())
        .fold(1e-9, f64::max);
    let magnify = ((xr.1 - xr.0) / 10.0 / largest).max(1.0).round();
    // The map holds the arrows' tips too.
    let tips = stations
        .iter()
        .map(|s| (s.1 .0 + s.2 .0 * magnify, s.1 .1 + s.2 .1 * magnify));
    let all = stations
        .iter()
        .map(|s| s.1)
        .chain(tips)
        .chain(std::iter::once(target));
    let (xr, yr) = bounds(all.filter(|p| p.0.is_finite() && p.1.is_finite()), 0.8);
    let caption = format!(
        "{title}: residual per station, ×{magnify:.0} (largest {:.2} mm)",
        largest * 1e3
    );
    let mut chart = chart(&root, path, caption, xr, yr, ("x (m)", "y (m)"))?;
    chart
        .draw_series(stations.iter().map(|s| Circle::new(s.1, 4, BLUE.filled())))
        .map_err(&e)?
        .label("station (truth)")
        .legend(|(x, y)| Circle::new((x + 10, y), 4, BLUE.filled()));
    chart
        .draw_series(stations.iter().map(|s| {
            let (x, y) = s.1;
            PathElement::new(
                [(x, y), (x + s.2 .0 * magnify, y + s.2 .1 * magnify)],
                RED.stroke_width(3),
            )
        }))
        .map_err(&e)?
        .label("residual (vision − truth)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED.stroke_width(3)));
    chart
        .draw_series(stations.iter().map(|s| {
            Text::new(
                s.0.clone(),
                (s.1 .0 + (xr.1 - xr.0) * 0.008, s.1 .1),
                ("sans-serif", 14).into_font(),
            )
        }))
        .map_err(&e)?;
    chart
        .draw_series(std::iter::once(Circle::new(target, 6, BLACK.filled())))
        .map_err(&e)?
        .label("LED target")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.filled()));
    finish(&root, &mut chart, true, path)
}

//! The plots of `agvloc sim --plots DIR` (PNG): the trajectory against the truth, the errors
//! over time (as the paper's Fig. 15), agvloc's covariance ellipses along the path, and for
//! the static scenario the error at each station (as the paper's Table 1).

use agvloc_mocks::sim::{Output, Report, AGVLOC, METHODS, N_METHODS, PAPER};
use anyhow::anyhow;
use nalgebra::{Matrix2, SymmetricEigen};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

const SIZE: (u32, u32) = (1200, 800);
/// One colour per method, in METHODS order.
const COLOURS: [RGBColor; N_METHODS] = [
    RGBColor(150, 150, 150),
    RGBColor(230, 120, 20),
    RGBColor(200, 30, 60),
    RGBColor(240, 170, 200),
    RGBColor(130, 60, 170),
    RGBColor(30, 150, 60),
    RGBColor(20, 90, 220),
];

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the embedded font as plotters' "sans-serif".
pub fn register_font() -> anyhow::Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow!("the embedded plot font is unreadable"))
}

fn err<E: std::fmt::Debug>(path: &Path) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow!("cannot draw {}: {e:?}", path.display())
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A white chart on `root` with a caption, axes from `x` and `y`, and their descriptions.
fn chart<'a, 'b>(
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
fn finish<'a, 'b>(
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

/// Writes the plots of `report` into `dir`; returns the files written.
pub fn plots(report: &Report, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    register_font()?;
    let mut written = Vec::new();
    if report.stations.is_empty() {
        written.push(trajectory(report, &dir.join("trajectory.png"))?);
        written.push(errors(report, &dir.join("errors.png"))?);
        written.push(ellipses(report, &dir.join("covariance.png"))?);
    } else {
        written.push(stations(report, &dir.join("stations.png"))?);
    }
    Ok(written)
}

fn bounds(points: impl Iterator<Item = (f64, f64)>, margin: f64) -> ((f64, f64), (f64, f64)) {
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

fn trajectory(r: &Report, path: &Path) -> anyhow::Result<PathBuf> {
    let e = err(path);
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    let (xr, yr) = bounds(r.truth.iter().map(|(_, p)| (p[0], p[1])), 0.3);
    let caption = format!("{}: control-centre path, seed {}", r.scenario, r.seed);
    let mut chart = chart(&root, path, caption, xr, yr, ("x (m)", "y (m)"))?;
    chart
        .draw_series(LineSeries::new(
            r.truth.iter().map(|(_, p)| (p[0], p[1])),
            BLACK.stroke_width(3),
        ))
        .map_err(&e)?
        .label("truth")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    for i in [PAPER, AGVLOC] {
        let c = COLOURS[i];
        chart
            .draw_series(LineSeries::new(
                r.outputs[i].iter().map(|o| (o.pose[0], o.pose[1])),
                c.stroke_width(1),
            ))
            .map_err(&e)?
            .label(METHODS[i])
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .draw_series(std::iter::once(Circle::new((0.0, 0.0), 6, BLACK.filled())))
        .map_err(&e)?
        .label("LED target")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.filled()));
    finish(&root, &mut chart, true, path)
}

fn errors(r: &Report, path: &Path) -> anyhow::Result<PathBuf> {
    let e = err(path);
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    let valid = |o: &&Output| o.validity.is_valid();
    let top = r.outputs[1..]
        .iter()
        .flatten()
        .filter(valid)
        .map(|o| o.position_error_m() * 1e3)
        .fold(5.0, f64::max)
        .min(60.0)
        * 1.05;
    let caption = format!(
        "{}: position error over time (paper Fig. 15), seed {}",
        r.scenario, r.seed
    );
    let desc = ("time (s)", "position error (mm)");
    let mut chart = chart(&root, path, caption, (0.0, r.duration_s), (0.0, top), desc)?;
    for (i, outputs) in r.outputs.iter().enumerate() {
        let c = COLOURS[i];
        let width = if i == 0 { 1 } else { 2 };
        chart
            .draw_series(LineSeries::new(
                outputs
                    .iter()
                    .filter(valid)
                    .map(|o| (o.t_s, (o.position_error_m() * 1e3).min(top))),
                c.stroke_width(width),
            ))
            .map_err(&e)?
            .label(METHODS[i])
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    finish(&root, &mut chart, true, path)
}

/// The 3σ ellipse of a 2×2 covariance, magnified, as a closed polygon around (x, y).
fn ellipse(x: f64, y: f64, cov: &Matrix2<f64>, magnify: f64) -> Vec<(f64, f64)> {
    let eig = SymmetricEigen::new(*cov);
    let axes = eig.eigenvalues.map(|v| 3.0 * v.max(0.0).sqrt() * magnify);
    (0..=48)
        .map(|k| {
            let a = k as f64 / 48.0 * std::f64::consts::TAU;
            let p = eig.eigenvectors * nalgebra::Vector2::new(axes[0] * a.cos(), axes[1] * a.sin());
            (x + p[0], y + p[1])
        })
        .collect()
}

fn ellipses(r: &Report, path: &Path) -> anyhow::Result<PathBuf> {
    const MAGNIFY: f64 = 50.0;
    let e = err(path);
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    let (xr, yr) = bounds(r.truth.iter().map(|(_, p)| (p[0], p[1])), 0.6);
    let caption = format!("agvloc's 3σ position ellipses every 2 s, magnified {MAGNIFY}×");
    let mut chart = chart(&root, path, caption, xr, yr, ("x (m)", "y (m)"))?;
    chart
        .draw_series(LineSeries::new(
            r.truth.iter().map(|(_, p)| (p[0], p[1])),
            BLACK.stroke_width(1),
        ))
        .map_err(&e)?;
    let mut next = 0.0;
    for o in &r.outputs[AGVLOC] {
        if o.t_s < next {
            continue;
        }
        next = o.t_s + 2.0;
        let c2 = o.cov.fixed_view::<2, 2>(0, 0).into_owned();
        let colour = if o.validity.is_valid() {
            COLOURS[AGVLOC]
        } else {
            RED
        };
        chart
            .draw_series(std::iter::once(PathElement::new(
                ellipse(o.pose[0], o.pose[1], &c2, MAGNIFY),
                colour.stroke_width(2),
            )))
            .map_err(&e)?;
    }
    finish(&root, &mut chart, false, path)
}

fn stations(r: &Report, path: &Path) -> anyhow::Result<PathBuf> {
    let e = err(path);
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    let top = r
        .stations
        .iter()
        .flat_map(|s| s.errors.iter().map(|e| e.0))
        .filter(|v| v.is_finite())
        .fold(1.0, f64::max);
    let n = r.stations.len() as f64;
    let caption = format!(
        "paper-static: error of the mean pose per station (paper Table 1), seed {}",
        r.seed
    );
    let desc = ("station", "position error (mm)");
    let mut chart = chart(&root, path, caption, (0.5, n + 0.5), (0.0, top * 1.1), desc)?;
    for i in 0..N_METHODS {
        let c = COLOURS[i];
        let dx = (i as f64 - 3.0) * 0.1;
        chart
            .draw_series(
                r.stations
                    .iter()
                    .enumerate()
                    .map(|(k, s)| Circle::new(((k + 1) as f64 + dx, s.errors[i].0), 5, c.filled())),
            )
            .map_err(&e)?
            .label(METHODS[i])
            .legend(move |(x, y)| Circle::new((x + 10, y), 5, c.filled()));
    }
    finish(&root, &mut chart, true, path)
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

//! The plots of `agvloc sim --plots DIR` (PNG): the trajectory against the truth, the errors
//! over time (as the paper's Fig. 15), agvloc's covariance ellipses along the path, and for
//! the static scenario the error at each station (as the paper's Table 1).

use super::plot::{bounds, chart, err, finish, register_font, SIZE};
use agvloc_mocks::sim::{Output, Report, AGVLOC, METHODS, N_METHODS, PAPER};
use nalgebra::{Matrix2, SymmetricEigen};
use plotters::prelude::*;
use std::path::{Path, PathBuf};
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
    let like = if r.scenario.is_long_path() {
        ""
    } else {
        " (paper Fig. 15)"
    };
    let caption = format!(
        "{}: position error over time{like}, seed {}",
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

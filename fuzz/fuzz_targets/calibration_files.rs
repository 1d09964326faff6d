//! The calibration files are operator input: camera.toml, target.toml, targets.toml, calibration.toml and the
//! CSV measurements of `agvloc calibrate` must parse or give an error on any bytes, never
//! panic; and whatever parses must go through the solvers without a panic.
#![no_main]

use agvloc_fusion::calibration::{control_centre, place_target, rotation_centre, ControlFit};
use agvloc_fusion::files::{
    parse_balls_csv, parse_calibration, parse_camera, parse_leds_csv, parse_stations_csv,
    parse_path_csv, parse_target, parse_targets, parse_views_csv,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = parse_calibration(&text, "calibration.toml");
    let _ = parse_camera(&text, "camera.toml");
    let _ = parse_target(&text, "target.toml");
    // A set's `file` entries resolve under a folder that does not exist (an absolute one is
    // read: `files::read` takes only regular files of at most 16 MiB).
    let _ = parse_targets(&text, "/nonexistent/targets.toml");
    let _ = parse_leds_csv(&text, "leds.csv");
    if let Ok(balls) = parse_balls_csv(&text, "balls.csv") {
        let pairs: Vec<_> = balls.iter().map(|b| (b.cmm_m, b.world_m)).collect();
        let _ = place_target(&pairs);
    }
    if let Ok(views) = parse_views_csv(&text, "views.csv") {
        let poses: Vec<_> = views.into_iter().map(|(_, v)| v).collect();
        let _ = rotation_centre(&poses);
    }
    if let Ok(stations) = parse_stations_csv(&text, "stations.csv") {
        let s: Vec<_> = stations.into_iter().map(|(_, s)| s).collect();
        let _ = control_centre(&s, ControlFit::Full);
        let _ = control_centre(&s, ControlFit::Offset);
    }
    // A route through a hall of two boards (the placement check's input).
    if let Ok(route) = parse_path_csv(&text, "route.csv") {
        let wall = |id: u16, x: f64| agvloc_fusion::handover::Placement {
            id,
            centre_m: nalgebra::Vector2::new(x, -6.5),
            normal_rad: std::f64::consts::FRAC_PI_2,
        };
        let config = agvloc_fusion::handover::HandoverConfig::default();
        let _ = agvloc_fusion::handover::coverage(
            &config,
            &[wall(1, 2.0), wall(2, 12.0)],
            &route,
            &nalgebra::Vector2::new(2.83, 0.0),
        );
    }
});

//! Where the second camera's gain goes, seed by seed: `agvloc sim --scenario long-path` run
//! with one camera and with two on the same data, once as simulated and again with one error
//! source of the sensor model switched off at a time. Prints agvloc's position RMSE (mm) with
//! one and two cameras and their ratio (the issue's target: at most 0.75).
//!
//! ```sh
//! cargo run --release -p agvloc-mocks --example two_camera_budget -- $(seq 1 10)
//! ```
//!
//! It changes nothing in what `agvloc sim` measures; it is the instrument behind the
//! "Why not 0.71" paragraph of `docs/accuracy.md`.

mod common;

use agvloc_fusion::relation::DEFAULT_PRIOR_SD;
use agvloc_mocks::calibration::{calibrated_agv, calibrated_back_chain, Method, Procedure};
use agvloc_mocks::sensors::SensorModel;
use agvloc_mocks::sim::{run_cameras_with, Scenario, AGVLOC};

/// A name, what it switches off in the model, the calibration the AGV gets, and whether the
/// fusion learns the two chains' relation (docs/fusion.md).
type Variant = (&'static str, fn(&mut SensorModel), Method, bool);

const VARIANTS: [Variant; 8] = [
    ("as simulated", |_| {}, Method::Agvloc, true),
    ("relation not learnt", |_| {}, Method::Agvloc, false),
    ("calibration ideal", |_| {}, Method::Ideal, true),
    (
        "vision white (no vibration)",
        |m| m.vision_white_fraction = 1.0,
        Method::Agvloc,
        true,
    ),
    (
        "odometry ideal",
        common::odometry_ideal,
        Method::Agvloc,
        true,
    ),
    ("no wheel slip", |m| m.slip.2 = 0.0, Method::Agvloc, true),
    (
        "wheel speeds exact",
        |m| m.wheel_speed_sd = (0.0, 0.0),
        Method::Agvloc,
        true,
    ),
    (
        "steering exact",
        |m| m.steer_sd_rad = (0.0, 0.0),
        Method::Agvloc,
        true,
    ),
];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seeds = common::seeds("two_camera_budget", "SEED...", &args);
    println!(
        "{:>4}  {:<28} {:>10} {:>10} {:>7}",
        "seed", "variant", "one", "two", "ratio"
    );
    // Per variant, the sums of squared RMSEs over the seeds (the docs' RMS over seeds).
    let mut sums = [(0.0f64, 0.0f64); VARIANTS.len()];
    for &seed in &seeds {
        for (i, (name, switch_off, method, learnt)) in VARIANTS.iter().enumerate() {
            let mut model = SensorModel::default();
            switch_off(&mut model);
            let p = Procedure::default();
            let chains = calibrated_agv(&model, *method, &p, seed)
                .and_then(|f| Ok((f, calibrated_back_chain(&model, *method, &p, seed)?)));
            let (front, back) = match chains {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("two_camera_budget: seed {seed}, {name}: calibration failed: {e}");
                    continue;
                }
            };
            let relation = if *learnt {
                DEFAULT_PRIOR_SD
            } else {
                [0.0, 0.0]
            };
            let rmse = |back: Option<_>| {
                run_cameras_with(
                    Scenario::LongPath,
                    &front,
                    back,
                    relation,
                    None,
                    &mut |_| {},
                )
                .methods[AGVLOC]
                    .position_rmse_mm
            };
            let (one, two) = (rmse(None), rmse(Some(&back)));
            sums[i].0 += one * one;
            sums[i].1 += two * two;
            println!(
                "{seed:>4}  {name:<28} {one:>10.3} {two:>10.3} {:>7.3}",
                two / one
            );
        }
    }
    println!("\nRMS over the seeds:");
    for ((name, ..), (one, two)) in VARIANTS.iter().zip(sums) {
        let n = seeds.len() as f64;
        let (one, two) = ((one / n).sqrt(), (two / n).sqrt());
        println!(
            "      {name:<28} {one:>10.3} {two:>10.3} {:>7.3}",
            two / one
        );
    }
}

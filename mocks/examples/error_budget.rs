//! Where agvloc's error comes from, seed by seed: the same simulated AGV and path
//! (`agvloc sim`'s paper-kinematic) run again with one error source of the sensor model
//! switched off at a time, and once with agvloc's estimator told that vision is white. Prints
//! position RMSE (mm) of the paper's VLPO + SR-CDKF and of agvloc, and their ratio.
//!
//! ```sh
//! cargo run --release -p agvloc-mocks --example error_budget -- 13 1
//! cargo run --release -p agvloc-mocks --example error_budget -- --render 27
//! ```
//!
//! `--render` renders every frame through the vision library (`agvloc sim --vision render`),
//! about 4 s per variant and seed.
//!
//! It changes nothing in what `agvloc sim` measures; it is the instrument behind the
//! "beyond seed 10" paragraph of `docs/accuracy.md`.

mod common;

use agvloc_fusion::node::VisionCorrelation;
use agvloc_mocks::calibration::{calibrated_agv, Method, Procedure};
use agvloc_mocks::sensors::{SensorModel, VisionMode};
use agvloc_mocks::sim::{
    kinematic_recording, run_methods, score, Pipelines, Scenario, AGVLOC, PAPER, SETTLE_S,
};

/// A name, what it switches off in the model, what it changes in agvloc's pipeline.
type Variant = (&'static str, fn(&mut SensorModel), fn(&mut Pipelines));

/// The variants: a name, what it switches off, what agvloc is told differently. (The
/// hardware as drawn, with no calibration to leave residuals, is `agvloc sim --calibration
/// ideal`.)
const VARIANTS: [Variant; 8] = [
    ("as simulated", |_| {}, |_| {}),
    (
        "vision white (no vibration)",
        |m| m.vision_white_fraction = 1.0,
        |_| {},
    ),
    ("odometry ideal", common::odometry_ideal, |_| {}),
    (
        "tyres exact (no scale error)",
        |m| m.tyre_scale_range = 0.0,
        |_| {},
    ),
    (
        "gyro ideal",
        |m| {
            m.gyro_noise.0 = 0.0;
            m.gyro_bias_sd_radps = 0.0;
            m.gyro_bias_walk.0 = 0.0;
        },
        |_| {},
    ),
    (
        "platform unquantised",
        |m| m.platform_step_rad = 1e-12,
        |_| {},
    ),
    (
        "agvloc told vision is white",
        |_| {},
        |p| p.agvloc_vision_correlation = VisionCorrelation::default(),
    ),
    (
        "agvloc without the scale state",
        |_| {},
        |p| p.agvloc_estimator.scale.estimate = false,
    ),
];

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let render = args.first().is_some_and(|a| a == "--render");
    if render {
        args.remove(0);
    }
    let seeds = common::seeds("error_budget", "[--render] SEED...", &args);
    println!(
        "{:>4}  {:<28} {:>12} {:>10} {:>7}",
        "seed", "variant", "paper", "agvloc", "ratio"
    );
    for seed in seeds {
        for (name, switch_off, tell) in VARIANTS {
            let mut model = SensorModel::default();
            if render {
                model.vision = VisionMode::Render;
            }
            switch_off(&mut model);
            let agv = match calibrated_agv(&model, Method::Agvloc, &Procedure::default(), seed) {
                Ok(a) => a,
                Err(e) => {
                    eprintln!("error_budget: seed {seed}, {name}: calibration failed: {e}");
                    continue;
                }
            };
            let (rec, end_s) = kinematic_recording(Scenario::PaperKinematic, &agv, None);
            let mut pipelines = Pipelines::for_agv(&agv);
            tell(&mut pipelines);
            let m = score(
                &run_methods(&rec, &pipelines, &agv.model).outputs,
                SETTLE_S,
                end_s,
            );
            let (paper, ours) = (m[PAPER].position_rmse_mm, m[AGVLOC].position_rmse_mm);
            println!(
                "{seed:>4}  {name:<28} {paper:>12.2} {ours:>10.2} {:>7.3}",
                ours / paper
            );
        }
    }
}

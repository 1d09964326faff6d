//! What the error-budget examples share: their seed arguments and the switches of the sensor
//! model they turn off.

use agvloc_mocks::sensors::SensorModel;

/// The seeds of `args` (default: seed 1), or the example's usage on stderr and exit 2.
pub fn seeds(example: &str, usage: &str, args: &[String]) -> Vec<u64> {
    match args
        .iter()
        .map(|s| s.parse())
        .collect::<Result<Vec<u64>, _>>()
    {
        Ok(s) if !s.is_empty() => s,
        Ok(_) => vec![1],
        Err(e) => {
            eprintln!("{example}: {usage}: seeds are whole numbers ({e})");
            std::process::exit(2);
        }
    }
}

/// The odometry without any error: the wheels' speeds, scales and steering exact, no slip,
/// the tyres as drawn.
pub fn odometry_ideal(m: &mut SensorModel) {
    m.wheel_speed_sd = (0.0, 0.0);
    m.wheel_scale_sd = 0.0;
    m.steer_sd_rad = (0.0, 0.0);
    m.slip.2 = 0.0;
    m.tyre_scale_range = 0.0;
}

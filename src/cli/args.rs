//! Value parsers for numeric options: every number on the command line is checked when it is
//! parsed, so that NaN, ∞ or an absurd value is refused with what was wrong, never silently
//! switching a check off (`NaN > limit` is false) or overflowing a conversion.

/// A number in `[min, max]` (both finite).
fn in_range(s: &str, min: f64, max: f64) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number"))?;
    if !v.is_finite() {
        return Err(format!("`{s}` is not a finite number"));
    }
    if v < min || v > max {
        return Err(format!("{v} is outside {min} ..= {max}"));
    }
    Ok(v)
}

/// Any finite number of a sane size (|x| ≤ 1e9): angles, offsets, rates of turn.
pub fn finite_f64(s: &str) -> Result<f64, String> {
    in_range(s, -1e9, 1e9)
}

/// A finite number above zero (≤ 1e9): rates, durations, timeouts, tolerances.
pub fn positive_f64(s: &str) -> Result<f64, String> {
    let v = in_range(s, 0.0, 1e9)?;
    if v == 0.0 {
        return Err("must be above 0".to_owned());
    }
    Ok(v)
}

/// A finite number ≥ 0 (≤ 1e9): noise levels, dust, a speed factor where 0 means "unpaced".
pub fn non_negative_f64(s: &str) -> Result<f64, String> {
    in_range(s, 0.0, 1e9)
}

/// A finite number above zero, as f32 (≤ 1e9).
pub fn positive_f32(s: &str) -> Result<f32, String> {
    positive_f64(s).map(|v| v as f32)
}

/// Two numbers `A,B` (or separated by any of `seps`), for `flag` whose form is `form`.
pub fn number_pair(s: &str, seps: &[char], flag: &str, form: &str) -> anyhow::Result<[f64; 2]> {
    let bad = || anyhow::anyhow!("{flag} wants {form}, not `{s}`");
    let v: Vec<f64> = s
        .split(seps)
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| bad())?;
    match v[..] {
        [a, b] => Ok([a, b]),
        _ => Err(bad()),
    }
}

/// A finite number above zero and at most `max`: a duration with an upper bound.
pub fn positive_at_most(s: &str, max: f64) -> Result<f64, String> {
    let v = positive_f64(s)?;
    if v > max {
        return Err(format!("{v} is more than {max}"));
    }
    Ok(v)
}

/// A rate in frames per second, 0 (none) ..= 25 (the camera's).
pub fn frame_rate_hz(s: &str) -> Result<f64, String> {
    in_range(s, 0.0, 25.0)
}

/// An angle in degrees, −360 ..= 360.
pub fn angle_deg(s: &str) -> Result<f64, String> {
    in_range(s, -360.0, 360.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_infinity_and_absurd_values_are_refused_with_the_reason() {
        for bad in ["NaN", "nan", "inf", "-inf", "infinity", "1e400"] {
            assert!(finite_f64(bad).unwrap_err().contains("finite"), "{bad}");
            assert!(positive_f64(bad).is_err(), "{bad}");
            assert!(positive_f32(bad).is_err(), "{bad}");
        }
        assert!(positive_f64("0").unwrap_err().contains("above 0"));
        assert!(positive_f64("-1").unwrap_err().contains("outside"));
        assert!(non_negative_f64("-0.5").is_err());
        assert!(angle_deg("400").unwrap_err().contains("outside"));
        assert!(finite_f64("abc").unwrap_err().contains("not a number"));
        assert_eq!(positive_f64("2.5"), Ok(2.5));
        assert_eq!(non_negative_f64("0"), Ok(0.0));
        assert_eq!(angle_deg("-90"), Ok(-90.0));
        assert_eq!(positive_f32("5"), Ok(5.0));
    }
}

/// `--chain front|back`: the camera chain a node serves: the front one's topics
/// (`camera/frame`, `platform/state`, `vision/blobs`) or the back one's (`back/…`), and camera
/// id 0 or 1 on `vision/pose` (docs/targets.md, "Two cameras").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum ChainArg {
    /// The front camera (camera 0), or the only one.
    #[default]
    Front,
    /// The back camera (camera 1).
    Back,
}

impl From<ChainArg> for agvloc_bus::topic::Chain {
    fn from(c: ChainArg) -> Self {
        match c {
            ChainArg::Front => Self::Front,
            ChainArg::Back => Self::Back,
        }
    }
}

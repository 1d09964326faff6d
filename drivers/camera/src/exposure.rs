//! The exposure controller for LEDs (`docs/camera.md`).
//!
//! The LEDs' image brightness falls with the square of the distance: about 8× between 3.5 and
//! 10 m. A saturated LED's centroid is biased (its flat top hides the spot's shape), a dim one is
//! noisy. The controller keeps the *brightest* LED's peak inside a band below saturation:
//!
//! - inside the band nothing changes (hysteresis: the band is wide, ±20 % about its middle);
//! - outside it, the exposure is scaled so that the peak lands in the band's middle (the peak is
//!   proportional to the exposure: the LEDs are far brighter than the hall, and the frame's dark
//!   level is subtracted); a saturated peak says only "too bright", so the exposure is halved;
//! - a step is at most ×4 or ÷4, and within `[min_us, max_us]`;
//! - after a change, frames still exposed with the old value are ignored (a camera applies a new
//!   exposure one or two frames late), so the controller never hunts;
//! - frames without any LED change nothing (the target may be hidden).

use serde::Serialize;

/// Settings of the controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ExposureConfig {
    /// Full scale of the pixel values, DN (255 for Mono8).
    pub full_scale_dn: f64,
    /// The band's lower edge, as a fraction of full scale.
    pub low: f64,
    /// The band's upper edge, as a fraction of full scale.
    pub high: f64,
    /// Dark level, DN (subtracted before scaling).
    pub dark_dn: f64,
    /// Shortest exposure, µs.
    pub min_us: f64,
    /// Longest exposure, µs.
    pub max_us: f64,
}

impl Default for ExposureConfig {
    /// Mono8, peak kept in 56–84 % of full scale (143–214 DN), 20 µs to 20 ms.
    fn default() -> Self {
        Self {
            full_scale_dn: 255.0,
            low: 0.56,
            high: 0.84,
            dark_dn: 4.0,
            min_us: 20.0,
            max_us: 20_000.0,
        }
    }
}

impl ExposureConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.full_scale_dn.is_finite()
            && self.full_scale_dn > 0.0
            && self.dark_dn.is_finite()
            && self.dark_dn >= 0.0
            && self.dark_dn < self.low * self.full_scale_dn
            && (0.0..1.0).contains(&self.low)
            && self.low < self.high
            && self.high < 1.0
            && self.min_us.is_finite()
            && self.min_us > 0.0
            && self.max_us.is_finite()
            && self.min_us <= self.max_us;
        if ok {
            Ok(())
        } else {
            Err(format!("exposure control: inconsistent settings {self:?} (0 < low < high < 1, 0 < min ≤ max)"))
        }
    }
}

/// Why the controller did what it did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// The peak is in the band.
    InBand,
    /// Saturated: exposure halved.
    Saturated,
    /// Too bright.
    TooBright,
    /// Too dim.
    TooDim,
    /// At a limit already.
    AtLimit,
    /// The frame was exposed before the last change took effect.
    Settling,
    /// No LED in the frame.
    NoLeds,
}

/// What the controller decided for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Decision {
    /// A new exposure to set, µs.
    pub set_us: Option<f64>,
    /// Why.
    pub reason: Reason,
}

/// The controller's state.
#[derive(Debug, Clone, PartialEq)]
pub struct ExposureController {
    config: ExposureConfig,
    /// The exposure last asked for, µs.
    asked_us: Option<f64>,
    /// Changes made.
    pub changes: u64,
    /// Frames whose brightest LED was saturated.
    pub saturated_frames: u64,
}

impl ExposureController {
    /// A controller (settings validated by the caller).
    pub fn new(config: ExposureConfig) -> Self {
        Self {
            config,
            asked_us: None,
            changes: 0,
            saturated_frames: 0,
        }
    }

    /// The pixels' full scale and dark level (the camera's format, known once it is open).
    pub fn set_full_scale(&mut self, full_scale_dn: f64, dark_dn: f64) {
        if full_scale_dn.is_finite() && full_scale_dn > 0.0 && dark_dn >= 0.0 {
            self.config.full_scale_dn = full_scale_dn;
            self.config.dark_dn = dark_dn;
        }
    }

    /// The settings.
    pub fn config(&self) -> &ExposureConfig {
        &self.config
    }

    /// Whether a peak of `peak_dn` is saturated.
    pub fn saturated(&self, peak_dn: f64) -> bool {
        peak_dn >= self.config.full_scale_dn - 0.5
    }

    /// One frame exposed for `frame_exposure_us` whose brightest LED peaks at `peak_dn`
    /// (`None`: no LED seen).
    pub fn frame(&mut self, frame_exposure_us: f64, peak_dn: Option<f64>) -> Decision {
        let c = self.config;
        let decide = |set_us, reason| Decision { set_us, reason };
        if let Some(p) = peak_dn {
            if self.saturated(p) {
                self.saturated_frames += 1;
            }
        }
        if let Some(asked) = self.asked_us {
            if (frame_exposure_us - asked).abs() > 0.02 * asked {
                return decide(None, Reason::Settling);
            }
        }
        let Some(peak) = peak_dn.filter(|p| p.is_finite()) else {
            return decide(None, Reason::NoLeds);
        };
        if !(frame_exposure_us.is_finite() && frame_exposure_us > 0.0) {
            return decide(None, Reason::NoLeds);
        }
        let fs = c.full_scale_dn;
        let (lo, hi) = (c.low * fs, c.high * fs);
        let mid = 0.5 * (lo + hi);
        let (factor, reason) = if self.saturated(peak) {
            (0.5, Reason::Saturated)
        } else if peak > hi {
            ((mid - c.dark_dn) / (peak - c.dark_dn), Reason::TooBright)
        } else if peak < lo {
            let signal = (peak - c.dark_dn).max(1.0);
            ((mid - c.dark_dn) / signal, Reason::TooDim)
        } else {
            return decide(None, Reason::InBand);
        };
        let want = (frame_exposure_us * factor.clamp(0.25, 4.0)).clamp(c.min_us, c.max_us);
        if (want - frame_exposure_us).abs() < 0.01 * frame_exposure_us {
            return decide(None, Reason::AtLimit);
        }
        self.asked_us = Some(want);
        self.changes += 1;
        decide(Some(want), reason)
    }

    /// The device set `us` (its own rounding) for the last request.
    pub fn device_set(&mut self, us: f64) {
        if us.is_finite() && us > 0.0 {
            self.asked_us = Some(us);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A simulated LED: peak proportional to the exposure above the dark level, clipped.
    fn peak(gain_dn_per_us: f64, exposure_us: f64) -> f64 {
        (4.0 + gain_dn_per_us * exposure_us).min(255.0)
    }

    #[test]
    fn brings_any_distance_into_the_band_and_stays_there() {
        // From 3.5 m (bright) to 10 m (8× dimmer), from a badly chosen start.
        for gain in [0.5, 0.2, 0.0625, 0.02] {
            for start in [50.0, 1000.0, 15_000.0] {
                let mut c = ExposureController::new(ExposureConfig::default());
                let mut exposure = start;
                let mut changes_late = 0;
                for k in 0..30 {
                    let d = c.frame(exposure, Some(peak(gain, exposure)));
                    if let Some(us) = d.set_us {
                        exposure = us;
                        if k > 10 {
                            changes_late += 1;
                        }
                    }
                }
                let p = peak(gain, exposure);
                assert!(
                    (143.0..=215.0).contains(&p),
                    "gain {gain} start {start}: peak {p} at {exposure} µs"
                );
                assert_eq!(changes_late, 0, "it settles and does not hunt");
            }
        }
    }

    #[test]
    fn ignores_frames_exposed_before_its_change_took_effect() {
        let mut c = ExposureController::new(ExposureConfig::default());
        let d = c.frame(1000.0, Some(255.0));
        assert_eq!(d.reason, Reason::Saturated);
        assert_eq!(d.set_us, Some(500.0));
        // Two frames still at 1000 µs: no second halving.
        for _ in 0..2 {
            assert_eq!(c.frame(1000.0, Some(255.0)).reason, Reason::Settling);
        }
        assert_eq!(c.changes, 1);
        assert_eq!(c.saturated_frames, 3);
    }

    #[test]
    fn respects_its_limits_and_the_dark() {
        let cfg = ExposureConfig {
            max_us: 2000.0,
            ..ExposureConfig::default()
        };
        let mut c = ExposureController::new(cfg);
        let d = c.frame(1900.0, Some(20.0));
        assert_eq!(d.set_us, Some(2000.0));
        assert_eq!(c.frame(2000.0, Some(21.0)).reason, Reason::AtLimit);
        assert_eq!(c.frame(2000.0, None).reason, Reason::NoLeds);
        assert_eq!(c.frame(2000.0, Some(f64::NAN)).reason, Reason::NoLeds);
        assert!(ExposureConfig {
            low: 0.9,
            high: 0.5,
            ..cfg
        }
        .validate()
        .is_err());
    }
}

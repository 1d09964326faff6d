//! The sensor window (ROI readout, `docs/camera.md`): read out only a rectangle around the
//! target, which raises the frame rate and cuts the bandwidth many times (a 640×480 window of a
//! 2560×2048 sensor is 1/17 of it).
//!
//! The controller sees, for each frame, the blobs the vision found (in sensor pixels) and
//! whether the vision got a pose from them:
//!
//! - while the target is tracked, the window is kept around the blobs' bounding box; it moves
//!   only when a blob comes within `margin_px` of its edge (hysteresis), and then recentres on
//!   the box; a box larger than the window (close up) grows the window to hold it;
//! - after `lost_frames` frames in a row without a pose, the window opens to the full sensor
//!   (the vision searches the whole frame, as it does when lost);
//! - windows are aligned to the device's increments and clipped to the sensor.

use crate::Roi;
use serde::Serialize;

/// Settings of the window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WindowConfig {
    /// The sensor, pixels.
    pub sensor_width: u32,
    /// The sensor, pixels.
    pub sensor_height: u32,
    /// The window's usual size, pixels.
    pub width: u32,
    /// The window's usual size, pixels.
    pub height: u32,
    /// A blob nearer than this to the window's edge moves the window, pixels.
    pub margin_px: u32,
    /// Frames in a row without a pose before the window opens to the full sensor.
    pub lost_frames: u32,
    /// Alignment of offsets and sizes (the device's increment), pixels.
    pub align: u32,
}

impl WindowConfig {
    /// Checks the settings.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0
            || self.height == 0
            || self.width > self.sensor_width
            || self.height > self.sensor_height
        {
            return Err(format!(
                "window {}×{} must be non-empty and within the sensor's {}×{}",
                self.width, self.height, self.sensor_width, self.sensor_height
            ));
        }
        if self.align == 0 || self.align > 64 {
            return Err(format!(
                "window alignment {} must be 1 to 64 pixels",
                self.align
            ));
        }
        if 2 * self.margin_px >= self.width.min(self.height) {
            return Err(format!(
                "window margin {} px leaves no room in a {}×{} window",
                self.margin_px, self.width, self.height
            ));
        }
        Ok(())
    }

    /// The whole sensor.
    pub fn full(&self) -> Roi {
        Roi::full(self.sensor_width, self.sensor_height)
    }
}

/// The window's state.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowController {
    config: WindowConfig,
    current: Roi,
    misses: u32,
    /// Windows set.
    pub moves: u64,
    /// Times the window opened to the full sensor after losing the target.
    pub openings: u64,
}

fn align_down(v: u32, a: u32) -> u32 {
    v / a * a
}

fn align_up(v: u32, a: u32) -> u32 {
    v.div_ceil(a) * a
}

impl WindowController {
    /// A controller starting with the full sensor (settings validated by the caller).
    pub fn new(config: WindowConfig) -> Self {
        Self {
            current: config.full(),
            config,
            misses: 0,
            moves: 0,
            openings: 0,
        }
    }

    /// The window in use.
    pub fn current(&self) -> Roi {
        self.current
    }

    /// The device set `roi` (its own rounding): the window in use from now on.
    pub fn device_set(&mut self, roi: Roi) {
        if roi != self.current {
            self.moves += 1;
            if roi == self.config.full() {
                self.openings += 1;
            }
        }
        self.current = roi;
    }

    /// A window of at least the usual size holding `[x0, x1]×[y0, y1]` with margins, centred on
    /// it, aligned and within the sensor.
    fn around(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Roi {
        let c = &self.config;
        let m = f64::from(c.margin_px);
        let need_w = ((x1 - x0) + 2.0 * m).ceil().max(0.0) as u32;
        let need_h = ((y1 - y0) + 2.0 * m).ceil().max(0.0) as u32;
        let w = align_up(need_w.max(c.width), c.align).min(align_down(c.sensor_width, c.align));
        let h = align_up(need_h.max(c.height), c.align).min(align_down(c.sensor_height, c.align));
        let place = |centre: f64, size: u32, sensor: u32| -> u32 {
            let start = (centre - f64::from(size) / 2.0).max(0.0) as u32;
            align_down(start.min(sensor - size), c.align)
        };
        Roi {
            x: place(0.5 * (x0 + x1), w, c.sensor_width),
            y: place(0.5 * (y0 + y1), h, c.sensor_height),
            width: w,
            height: h,
        }
    }

    /// One frame's result: the blobs' centres in sensor pixels, and whether a pose came from
    /// them. Returns a new window to set, if it should change; the window in use changes when
    /// the device has set it ([`Self::device_set`]).
    pub fn frame(&mut self, blobs_px: &[(f64, f64)], pose: bool) -> Option<Roi> {
        let blobs: Vec<(f64, f64)> = blobs_px
            .iter()
            .copied()
            .filter(|(u, v)| u.is_finite() && v.is_finite())
            .collect();
        if !pose || blobs.is_empty() {
            self.misses = self.misses.saturating_add(1);
            let full = self.config.full();
            if self.misses >= self.config.lost_frames && self.current != full {
                return Some(full);
            }
            return None;
        }
        self.misses = 0;
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (u, v) in &blobs {
            x0 = x0.min(*u);
            y0 = y0.min(*v);
            x1 = x1.max(*u);
            y1 = y1.max(*v);
        }
        let m = f64::from(self.config.margin_px);
        let r = self.current;
        let inside = x0 >= f64::from(r.x) + m
            && y0 >= f64::from(r.y) + m
            && x1 <= f64::from(r.x) + f64::from(r.width) - m
            && y1 <= f64::from(r.y) + f64::from(r.height) - m;
        let full = self.current == self.config.full();
        let next = self.around(x0, y0, x1, y1);
        let area = |r: &Roi| u64::from(r.width) * u64::from(r.height);
        // A window grown for a target that has since become smaller shrinks again.
        let oversized = area(&self.current) > 2 * area(&next);
        if (inside && !full && !oversized) || next == self.current {
            return None;
        }
        Some(next)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn cfg() -> WindowConfig {
        WindowConfig {
            sensor_width: 2560,
            sensor_height: 2048,
            width: 640,
            height: 480,
            margin_px: 48,
            lost_frames: 3,
            align: 8,
        }
    }

    fn leds(cx: f64, cy: f64) -> Vec<(f64, f64)> {
        (0..9)
            .map(|k| {
                (
                    cx + 40.0 * f64::from(k % 3) - 40.0,
                    cy + 30.0 * f64::from(k / 3) - 30.0,
                )
            })
            .collect()
    }

    #[test]
    fn follows_the_target_with_hysteresis_and_opens_when_lost() {
        assert!(cfg().validate().is_ok());
        let mut w = WindowController::new(cfg());
        let r = w.frame(&leds(1000.0, 900.0), true).unwrap();
        w.device_set(r);
        assert_eq!((r.width, r.height), (640, 480));
        assert!(r.x.is_multiple_of(8) && r.y.is_multiple_of(8));
        for (u, v) in leds(1000.0, 900.0) {
            assert!(u > f64::from(r.x) + 48.0 && u < f64::from(r.x + r.width) - 48.0);
            assert!(v > f64::from(r.y) + 48.0 && v < f64::from(r.y + r.height) - 48.0);
        }
        // Small motion: no move.
        assert_eq!(w.frame(&leds(1050.0, 920.0), true), None);
        // Larger: the window follows and holds every blob again.
        let r2 = w.frame(&leds(1300.0, 1000.0), true).unwrap();
        w.device_set(r2);
        assert!(r2.x > r.x);
        assert!(r2.within(2560, 2048));
        // Lost for three frames: the full sensor.
        assert_eq!(w.frame(&[], false), None);
        assert_eq!(w.frame(&leds(1300.0, 1000.0), false), None);
        let full = w.frame(&[], false).unwrap();
        assert_eq!(full, Roi::full(2560, 2048));
        w.device_set(full);
        assert_eq!(w.openings, 1);
    }

    #[test]
    fn grows_for_a_large_target_and_stays_on_the_sensor() {
        let mut w = WindowController::new(cfg());
        let big: Vec<(f64, f64)> = vec![(10.0, 5.0), (900.0, 700.0)];
        let r = w.frame(&big, true).unwrap();
        w.device_set(r);
        assert!(r.width >= 890 + 96 && r.height >= 695 + 96);
        assert!(r.within(2560, 2048));
        // The target shrinks (farther away): so does the window.
        let small = w.frame(&leds(450.0, 350.0), true).unwrap();
        assert_eq!((small.width, small.height), (640, 480));
        let corner: Vec<(f64, f64)> = vec![(2555.0, 2040.0), (2500.0, 2000.0)];
        let r = w.frame(&corner, true).unwrap();
        assert!(r.within(2560, 2048), "{r:?}");
        assert_eq!(r.x + r.width, 2560);
    }
}

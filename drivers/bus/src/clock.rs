//! One host clock for every message: nanoseconds of `CLOCK_MONOTONIC`.
//!
//! Every bus message carries the time of its physical event and the time it was published on
//! this clock. Live nodes read [`MonotonicClock`]; simulation and replay drive a [`ManualClock`]
//! so that processing follows message time, never the wall clock. Device clocks (an IMU's
//! sample counter, a PLC's millisecond timer) are carried onto the host clock by a
//! [`DeviceClockMapper`].

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};

/// A source of host time in nanoseconds.
pub trait Clock: Send + Sync {
    /// The current time, nanoseconds on the host's monotonic time line.
    fn now_ns(&self) -> u64;
}

/// The host's `CLOCK_MONOTONIC`: the same time line in every process on this machine.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
        // CLOCK_MONOTONIC is never negative; saturate rather than wrap if a kernel ever says so.
        (t.tv_sec.max(0) as u64)
            .saturating_mul(1_000_000_000)
            .saturating_add(t.tv_nsec.max(0) as u64)
    }
}

/// A clock that moves only when told: the time line of a simulation or a replay.
#[derive(Debug, Default)]
pub struct ManualClock {
    now_ns: AtomicU64,
}

impl ManualClock {
    /// A clock standing at `start_ns`.
    pub fn new(start_ns: u64) -> Self {
        Self {
            now_ns: AtomicU64::new(start_ns),
        }
    }

    /// Moves the clock to `t_ns`. Time never runs backwards: an earlier `t_ns` is ignored.
    pub fn set_ns(&self, t_ns: u64) {
        self.now_ns.fetch_max(t_ns, Ordering::AcqRel);
    }

    /// Moves the clock forward by `dt_ns`.
    pub fn advance_ns(&self, dt_ns: u64) {
        self.now_ns.fetch_add(dt_ns, Ordering::AcqRel);
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.load(Ordering::Acquire)
    }
}

/// Settings of a [`DeviceClockMapper`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceClockConfig {
    /// Nominal tick rate of the device counter, ticks per second (10 000 for XBus
    /// SampleTimeFine, 1 000 for the PLC's millisecond timer).
    pub ticks_per_s: f64,
    /// The counter wraps after this many ticks (2³² for a u32 counter).
    pub wrap_ticks: u64,
    /// Length of the fitting window, seconds of device time.
    pub window_s: f64,
    /// Largest believable drift of the device oscillator against the host, parts per million.
    /// A fit beyond this is clamped to it.
    pub max_drift_ppm: f64,
    /// A jump of the counter, or of the receive-minus-device offset, larger than this (seconds)
    /// is taken as a device reset or a host clock jump: the mapper starts again.
    pub reset_threshold_s: f64,
}

impl DeviceClockConfig {
    /// A u32 counter ticking at `ticks_per_s`, with a 20 s window, ±500 ppm and a 1 s reset
    /// threshold.
    pub fn u32_counter(ticks_per_s: f64) -> Self {
        Self {
            ticks_per_s,
            wrap_ticks: 1 << 32,
            window_s: 20.0,
            max_drift_ppm: 500.0,
            reset_threshold_s: 1.0,
        }
    }
}

/// Carries timestamps of a device's free-running counter onto the host clock.
///
/// Each sample pairs a device stamp with the host time the sample was received. Reception is
/// always *later* than the event by a transport delay that is positive and jittery, so the
/// mapping is fitted to the *lower envelope* of (host − device): in each half of a sliding window
/// the sample with the smallest delay is kept, and the line through the two gives offset and
/// drift. A mapped time is never later than the reception it came with. Counter wraps are
/// unwrapped; a counter that jumps (device reset) or an offset that jumps (host clock step)
/// restarts the fit.
#[derive(Debug, Clone)]
pub struct DeviceClockMapper {
    cfg: DeviceClockConfig,
    last_raw: Option<u64>,
    unwrapped: u64,
    /// (device seconds since first sample, host_ns − nominal mapping) samples in the window.
    window: VecDeque<(f64, f64)>,
    origin_host_ns: u64,
    last_host_ns: u64,
    resets: u64,
}

impl DeviceClockMapper {
    /// A mapper with no samples yet.
    pub fn new(cfg: DeviceClockConfig) -> Self {
        Self {
            cfg,
            last_raw: None,
            unwrapped: 0,
            window: VecDeque::new(),
            origin_host_ns: 0,
            last_host_ns: 0,
            resets: 0,
        }
    }

    /// How often the mapper restarted after a device reset or a clock jump.
    pub fn resets(&self) -> u64 {
        self.resets
    }

    fn restart(&mut self, raw: u64, host_ns: u64) {
        self.last_raw = Some(raw);
        self.unwrapped = 0;
        self.window.clear();
        self.origin_host_ns = host_ns;
        self.last_host_ns = host_ns;
    }

    /// Adds a sample (device counter `raw`, host reception time `host_ns`) to the fit and
    /// returns its stamp, to be carried onto the host clock by [`Self::host_time`]. Samples
    /// read in one burst share their reception time: observe them all, then map them all, so
    /// that each is mapped with what the whole burst says.
    pub fn observe(&mut self, raw: u64, host_ns: u64) -> DeviceStamp {
        let raw = raw % self.cfg.wrap_ticks;
        match self.last_raw {
            None => self.restart(raw, host_ns),
            Some(last) => {
                let step = (raw + self.cfg.wrap_ticks - last) % self.cfg.wrap_ticks;
                let step_s = step as f64 / self.cfg.ticks_per_s;
                let host_step_s = host_ns.saturating_sub(self.last_host_ns) as f64 * 1e-9;
                // A counter that went back (a "step" of nearly a whole wrap) or leapt far beyond
                // the host's elapsed time is a device reset.
                if step_s > host_step_s + self.cfg.reset_threshold_s {
                    self.resets += 1;
                    self.restart(raw, host_ns);
                } else {
                    self.unwrapped += step;
                    self.last_raw = Some(raw);
                    self.last_host_ns = host_ns;
                }
            }
        }
        let dev_s = self.unwrapped as f64 / self.cfg.ticks_per_s;
        let resid_ns = host_ns as f64 - self.origin_host_ns as f64 - dev_s * 1e9;
        if let Some(&(_, newest)) = self.window.back() {
            if (resid_ns - newest).abs() > self.cfg.reset_threshold_s * 1e9 {
                // The host clock stepped (or the device restarted with a similar count).
                self.resets += 1;
                self.restart(raw, host_ns);
                return self.observe(raw, host_ns);
            }
        }
        self.window.push_back((dev_s, resid_ns));
        while let Some(&(first, _)) = self.window.front() {
            if dev_s - first > self.cfg.window_s {
                self.window.pop_front();
            } else {
                break;
            }
        }
        DeviceStamp {
            epoch: self.resets,
            dev_s,
            host_ns,
        }
    }

    /// The host time of an observed stamp: never later than its reception. A stamp from
    /// before the last restart maps to its reception time.
    pub fn host_time(&self, stamp: DeviceStamp) -> u64 {
        if stamp.epoch != self.resets {
            return stamp.host_ns;
        }
        let mapped = self.origin_host_ns as f64 + stamp.dev_s * 1e9 + self.envelope_at(stamp.dev_s);
        (mapped.max(0.0) as u64).min(stamp.host_ns)
    }

    /// [`Self::observe`] and [`Self::host_time`] of one sample.
    pub fn map(&mut self, raw: u64, host_ns: u64) -> u64 {
        let s = self.observe(raw, host_ns);
        self.host_time(s)
    }

    /// The lower envelope of the residuals at device time `dev_s`: the smallest delay in the
    /// window, and once the window spans 2 s, the line through the smallest delays of its two
    /// halves (the drift), within the believable drift.
    fn envelope_at(&self, dev_s: f64) -> f64 {
        let (Some(&(t0, _)), Some(&(t1, _))) = (self.window.front(), self.window.back()) else {
            return 0.0;
        };
        let min_of = |keep: &dyn Fn(f64) -> bool| {
            self.window
                .iter()
                .filter(|(t, _)| keep(*t))
                .copied()
                .min_by(|a, b| a.1.total_cmp(&b.1))
        };
        let Some(lowest) = min_of(&|_| true) else {
            return 0.0;
        };
        if t1 - t0 < 2.0 {
            return lowest.1;
        }
        let mid = 0.5 * (t0 + t1);
        match (min_of(&|t| t < mid), min_of(&|t| t >= mid)) {
            (Some(a), Some(b)) if b.0 - a.0 > 1e-3 => {
                let max_slope = self.cfg.max_drift_ppm * 1e-6 * 1e9;
                let slope = ((b.1 - a.1) / (b.0 - a.0)).clamp(-max_slope, max_slope);
                a.1 + slope * (dev_s - a.0)
            }
            _ => lowest.1,
        }
    }
}

/// A device timestamp observed by a [`DeviceClockMapper`], not yet on the host clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceStamp {
    epoch: u64,
    dev_s: f64,
    host_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (splitmix64) for jitter in tests.
    fn rng(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn manual_clock_never_runs_backwards() {
        let c = ManualClock::new(100);
        c.set_ns(50);
        assert_eq!(c.now_ns(), 100);
        c.set_ns(200);
        c.advance_ns(5);
        assert_eq!(c.now_ns(), 205);
    }

    #[test]
    fn monotonic_clock_is_monotonic() {
        let c = MonotonicClock;
        let a = c.now_ns();
        let b = c.now_ns();
        assert!(b >= a && a > 0);
    }

    /// A 10 kHz counter with +80 ppm drift, an arbitrary offset, a u32 wrap in the middle and
    /// exponential transport jitter (mean 2 ms, never negative) is mapped to within 0.3 ms of the
    /// true event time once the window has filled, and never after reception.
    #[test]
    fn mapper_tracks_offset_drift_and_wrap_through_jitter() {
        let mut m = DeviceClockMapper::new(DeviceClockConfig::u32_counter(10_000.0));
        let mut s = 7u64;
        let start_tick: u64 = (1u64 << 32) - 10_000 * 30; // wraps 30 s in
        let host0 = 5_000_000_000_000u64;
        let drift = 80e-6;
        let mut worst_after_fill = 0.0f64;
        for k in 0..(60 * 60) {
            let t_true_s = k as f64 / 60.0;
            let ticks = start_tick + (t_true_s * 10_000.0 * (1.0 + drift)).round() as u64;
            let event_ns = host0 + (t_true_s * 1e9) as u64;
            let jitter_ns = (-(1.0 - rng(&mut s)).ln() * 2e6) as u64;
            let rx_ns = event_ns + 200_000 + jitter_ns;
            let mapped = m.map(ticks, rx_ns);
            assert!(mapped <= rx_ns);
            if t_true_s > 10.0 {
                let err = (mapped as f64 - event_ns as f64 - 200_000.0).abs();
                worst_after_fill = worst_after_fill.max(err);
            }
        }
        assert_eq!(m.resets(), 0);
        assert!(worst_after_fill < 3e5, "worst error {worst_after_fill} ns");
    }

    /// Ten samples 10 ms apart, read in one burst (one reception time): mapped together they
    /// keep their spacing and end at the reception.
    #[test]
    fn a_burst_keeps_its_spacing_when_observed_before_it_is_mapped() {
        let mut m = DeviceClockMapper::new(DeviceClockConfig::u32_counter(10_000.0));
        let rx = 9_000_000_000u64;
        let stamps: Vec<_> = (0..10u64).map(|k| m.observe(1_000 + k * 100, rx)).collect();
        let mapped: Vec<u64> = stamps.iter().map(|&s| m.host_time(s)).collect();
        for (k, t) in mapped.iter().enumerate() {
            assert_eq!(*t, rx - (9 - k as u64) * 10_000_000);
        }
    }

    #[test]
    fn mapper_restarts_on_device_reset() {
        let mut m = DeviceClockMapper::new(DeviceClockConfig::u32_counter(1000.0));
        let h0 = 1_000_000_000u64;
        for k in 0..100u64 {
            m.map(50_000 + k * 100, h0 + k * 100_000_000);
        }
        // The device restarts its counter at 0 while the host carries on.
        let mapped = m.map(0, h0 + 100 * 100_000_000);
        assert_eq!(m.resets(), 1);
        assert_eq!(mapped, h0 + 100 * 100_000_000);
        let next = m.map(100, h0 + 101 * 100_000_000);
        assert!(next <= h0 + 101 * 100_000_000);
        assert!(next >= h0 + 101 * 100_000_000 - 1_000);
    }
}

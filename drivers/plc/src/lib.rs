//! The PLC → PC odometry link (docs/protocols.md §3): receivers of the agvloc telegram over UDP or
//! TCP, every check of the protocol, sequence tracking, and the body twist from the
//! four-wheel-steering kinematics, published as `plc/wheels` and `odometry/twist`.
#![forbid(unsafe_code)]

pub mod geometry;
pub mod receiver;

use agvloc_bus::clock::{DeviceClockConfig, DeviceClockMapper};
use agvloc_bus::payload::{OdometryTwist, PlcWheels};
use agvloc_fusion::kinematics::{self, Geometry, OdometryConfig};
use agvloc_protocols::plc_telegram::{
    self, status, Limits, Sequence, SequenceTracker, StreamDecoder, Telegram, TelegramError,
};

/// Counters of everything the decoder rejected or noticed, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PlcErrors {
    /// CRC mismatches.
    pub crc: u64,
    /// Wrong magic (datagrams), or bytes skipped hunting for it (TCP).
    pub magic: u64,
    /// Wrong length.
    pub length: u64,
    /// Unknown telegram version.
    pub version: u64,
    /// NaN, infinite or out-of-range values.
    pub range: u64,
    /// Telegrams that never arrived (sequence gaps, less the late ones).
    pub lost: u64,
    /// Telegrams received twice (dropped).
    pub duplicate: u64,
    /// Telegrams arriving after a later one (dropped: the estimator has moved on).
    pub reordered: u64,
    /// Sequence restarts (a PLC reboot).
    pub restarts: u64,
    /// Telegrams that arrived in one read more than [`STALE_MS`] (PLC time) behind the newest of
    /// that read: a TCP backlog released at once. They are accepted, stamped back by their
    /// distance from the newest, never with the read's reception time.
    pub backlog: u64,
    /// Episodes of a PLC clock that stopped advancing while telegrams kept coming.
    pub clock_frozen: u64,
    /// Episodes of a PLC clock running at a rate off the host's by more than
    /// [`MAX_CLOCK_RATE_ERROR`].
    pub clock_drift: u64,
}

/// A telegram older than this (PLC time) than the newest telegram of the same TCP read was
/// part of a backlog (counted as such).
pub const STALE_MS: u32 = 250;
/// A PLC clock whose rate differs from the host's by more than this (over
/// [`CLOCK_WINDOW_NS`]) is faulty: 2 %, where a real PLC's oscillator is off by ppm and
/// reception jitter over the window makes at most 0.5 %.
pub const MAX_CLOCK_RATE_ERROR: f64 = 0.02;
/// Host time over which the PLC clock's rate is judged.
pub const CLOCK_WINDOW_NS: u64 = 4_000_000_000;

/// What is wrong with the PLC's clock, if anything.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum ClockFault {
    /// `plc_time_ms` stopped advancing.
    Frozen,
    /// `plc_time_ms` advances at a rate off the host's.
    Drift,
}

/// Watches the PLC's millisecond clock against reception times: a clock that stops or runs at
/// the wrong rate would carry every telegram to the wrong time. While it is faulty, telegrams
/// are stamped with their reception time instead (and the fault is reported).
#[derive(Debug, Clone, Default)]
struct ClockMonitor {
    last: Option<(u32, u64)>,
    /// (PLC ms, unwrapped, since the window began; reception ns).
    window: std::collections::VecDeque<(u64, u64)>,
    plc_unwrapped_ms: u64,
    frozen_run: u32,
    fault: Option<ClockFault>,
}

impl ClockMonitor {
    fn reset(&mut self) {
        *self = Self::default();
    }

    /// Observes an in-order telegram; returns whether a new fault episode began.
    fn observe(&mut self, plc_ms: u32, t_rx_ns: u64) -> Option<ClockFault> {
        let Some((last_ms, last_rx)) = self.last.replace((plc_ms, t_rx_ns)) else {
            self.window.push_back((0, t_rx_ns));
            return None;
        };
        let d_plc = plc_ms.wrapping_sub(last_ms);
        let d_rx = t_rx_ns.saturating_sub(last_rx);
        if d_plc > 60_000 {
            // A jump (PLC restart, or the clock set): judge afresh.
            self.window.clear();
            self.frozen_run = 0;
        }
        self.plc_unwrapped_ms += u64::from(d_plc.min(60_000));
        self.window.push_back((self.plc_unwrapped_ms, t_rx_ns));
        while self
            .window
            .front()
            .is_some_and(|&(_, rx)| t_rx_ns.saturating_sub(rx) > CLOCK_WINDOW_NS)
        {
            self.window.pop_front();
        }
        let before = self.fault;
        // Frozen: two telegrams in a row without the clock moving while the host moved on.
        if d_plc == 0 && d_rx > 20_000_000 {
            self.frozen_run += 1;
        } else if d_plc > 0 {
            self.frozen_run = 0;
        }
        let rate = match (self.window.front(), self.window.back()) {
            (Some(&(p0, r0)), Some(&(p1, r1)))
                if r1.saturating_sub(r0) >= CLOCK_WINDOW_NS * 3 / 4 =>
            {
                Some((p1 - p0) as f64 * 1e6 / (r1 - r0) as f64)
            }
            _ => None,
        };
        if self.frozen_run >= 2 {
            self.fault = Some(ClockFault::Frozen);
        } else if rate.is_some_and(|r| (r - 1.0).abs() > MAX_CLOCK_RATE_ERROR) {
            self.fault = Some(ClockFault::Drift);
        } else if self.fault == Some(ClockFault::Frozen) && d_plc > 0 {
            // Moving again: the rate is judged on a fresh window.
            self.fault = None;
            self.window.clear();
            self.window.push_back((self.plc_unwrapped_ms, t_rx_ns));
        } else if rate.is_some_and(|r| (r - 1.0).abs() <= MAX_CLOCK_RATE_ERROR / 2.0) {
            self.fault = None;
        }
        match (before, self.fault) {
            (b, Some(f)) if b != Some(f) => Some(f),
            _ => None,
        }
    }
}

/// A telegram that passed every check, with its event time on the host clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accepted {
    /// The telegram.
    pub telegram: Telegram,
    /// When it arrived, host ns.
    pub t_rx_ns: u64,
    /// The PLC's sample time carried onto the host clock, ns.
    pub t_event_ns: u64,
}

/// Checks telegrams and tracks their sequence. Feed it datagrams or TCP bytes.
#[derive(Debug, Clone)]
pub struct PlcDecoder {
    limits: Limits,
    tracker: SequenceTracker,
    stream: StreamDecoder,
    clock: DeviceClockMapper,
    monitor: ClockMonitor,
    errors: PlcErrors,
    skipped_before: u64,
    accepted: u64,
}

impl PlcDecoder {
    /// A decoder with the receiver's plausibility `limits`.
    pub fn new(limits: Limits) -> Self {
        Self {
            limits,
            tracker: SequenceTracker::default(),
            stream: StreamDecoder::new(limits),
            clock: DeviceClockMapper::new(DeviceClockConfig::u32_counter(1000.0)),
            monitor: ClockMonitor::default(),
            errors: PlcErrors::default(),
            skipped_before: 0,
            accepted: 0,
        }
    }

    /// What was rejected so far.
    pub fn errors(&self) -> PlcErrors {
        self.errors
    }

    /// Bytes skipped on TCP while hunting for the magic, over every connection.
    pub fn skipped_bytes(&self) -> u64 {
        self.skipped_before + self.stream.skipped_bytes
    }

    /// What is wrong with the PLC's clock now, if anything (telegrams are then stamped with
    /// their reception time).
    pub fn clock_fault(&self) -> Option<ClockFault> {
        self.monitor.fault
    }

    /// Telegrams accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    fn count(&mut self, e: &TelegramError) {
        match e {
            TelegramError::Crc { .. } => self.errors.crc += 1,
            TelegramError::Magic(_) => self.errors.magic += 1,
            TelegramError::Length(_) => self.errors.length += 1,
            TelegramError::Version(_) => self.errors.version += 1,
            TelegramError::Range { .. } => self.errors.range += 1,
        }
    }

    fn accept(&mut self, r: Result<Telegram, TelegramError>, t_rx_ns: u64) -> Option<Accepted> {
        let t = match r {
            Ok(t) => t,
            Err(e) => {
                tracing::debug!(error = %e, "PLC telegram rejected");
                self.count(&e);
                return None;
            }
        };
        match self.tracker.classify(t.seq) {
            Sequence::Duplicate => {
                self.errors.duplicate += 1;
                return None;
            }
            Sequence::Reordered => {
                // It was counted lost when the later one arrived; it is late, not lost.
                self.errors.reordered += 1;
                self.errors.lost = self.errors.lost.saturating_sub(1);
                return None;
            }
            Sequence::InOrder { lost } => self.errors.lost += u64::from(lost),
            Sequence::Restart => {
                self.errors.restarts += 1;
                self.monitor.reset();
            }
            Sequence::First => {}
        }
        self.accepted += 1;
        match self.monitor.observe(t.plc_time_ms, t_rx_ns) {
            Some(ClockFault::Frozen) => {
                self.errors.clock_frozen += 1;
                tracing::warn!("the PLC clock stopped: telegrams stamped on reception");
            }
            Some(ClockFault::Drift) => {
                self.errors.clock_drift += 1;
                tracing::warn!("the PLC clock runs off the host's: telegrams stamped on reception");
            }
            None => {}
        }
        let t_event_ns = if self.monitor.fault.is_some() {
            // Judged afresh once the clock is good again.
            self.clock = DeviceClockMapper::new(DeviceClockConfig::u32_counter(1000.0));
            t_rx_ns
        } else {
            self.clock.map(u64::from(t.plc_time_ms), t_rx_ns)
        };
        Some(Accepted {
            telegram: t,
            t_rx_ns,
            t_event_ns,
        })
    }

    /// A new TCP connection: its stream starts afresh (no partial telegram, no sequence past).
    pub fn new_connection(&mut self) {
        self.skipped_before += self.stream.skipped_bytes;
        self.stream = StreamDecoder::new(self.limits);
        self.tracker.reset();
        self.monitor.reset();
    }

    /// One UDP datagram, received at `t_rx_ns`.
    pub fn datagram(&mut self, bytes: &[u8], t_rx_ns: u64) -> Option<Accepted> {
        let r = plc_telegram::decode(bytes, &self.limits);
        self.accept(r, t_rx_ns)
    }

    /// TCP bytes received at `t_rx_ns`; accepted telegrams are appended to `out`.
    ///
    /// One read can return many telegrams (a backlog: the PLC's data waited in the kernel while
    /// the receiver served another connection). They all share one reception time, which is
    /// true only of the newest: older ones are stamped earlier by their PLC-time distance (those
    /// more than [`STALE_MS`] older are counted as `backlog`).
    pub fn stream(&mut self, bytes: &[u8], t_rx_ns: u64, out: &mut Vec<Accepted>) {
        let mut decoded = Vec::new();
        for &b in bytes {
            if let Some(r) = self.stream.push(b) {
                decoded.push(r);
            }
        }
        let newest = decoded
            .iter()
            .filter_map(|r| r.as_ref().ok().map(|t| t.plc_time_ms))
            .max_by_key(|&ms| ms.wrapping_sub(decoded_first_ms(&decoded)));
        for r in decoded {
            let (t_rx, backlog) = match (&r, newest) {
                (Ok(t), Some(n)) => {
                    let behind = n.wrapping_sub(t.plc_time_ms);
                    let behind = if behind > u32::MAX / 2 { 0 } else { behind };
                    (
                        t_rx_ns.saturating_sub(u64::from(behind) * 1_000_000),
                        behind > STALE_MS,
                    )
                }
                _ => (t_rx_ns, false),
            };
            self.errors.backlog += u64::from(backlog);
            if let Some(a) = self.accept(r, t_rx) {
                out.push(a);
            }
        }
    }
}

/// The PLC time of the first good telegram of a burst (the reference for ordering wrapped times).
fn decoded_first_ms(decoded: &[Result<Telegram, TelegramError>]) -> u32 {
    decoded
        .iter()
        .find_map(|r| r.as_ref().ok().map(|t| t.plc_time_ms))
        .unwrap_or(0)
}

/// The `plc/wheels` payload of a telegram.
pub fn wheels(t: &Telegram) -> PlcWheels {
    PlcWheels {
        steer_deg: t.steer_deg,
        speed_mps: t.speed_mps,
        plc_seq: t.seq,
        plc_time_ms: t.plc_time_ms,
        mode: t.mode,
        status: t.status,
    }
}

/// `odometry/twist` flag: the residual says a wheel slips.
pub const TWIST_SLIP: u32 = 1 << 0;
/// `odometry/twist` flag: the PLC says its odometry is invalid, or a wheel's data is bad.
pub const TWIST_INVALID: u32 = 1 << 1;

/// The `odometry/twist` payload of a telegram.
pub fn twist(t: &Telegram, geometry: &Geometry, config: &OdometryConfig) -> OdometryTwist {
    let o = kinematics::solve(
        geometry,
        t.steer_deg.map(|d| f64::from(d).to_radians()),
        t.speed_mps.map(f64::from),
        config,
    );
    twist_payload(&o, t.status & status::ODOMETRY_INVALID != 0)
}

/// The `odometry/twist` payload of a solved twist; `plc_invalid`: the PLC says its odometry is
/// invalid. Flags slip and invalid (a bad wheel, or `plc_invalid`); never a NaN on the bus.
pub fn twist_payload(o: &kinematics::Odometry, plc_invalid: bool) -> OdometryTwist {
    let mut flags = 0;
    if o.slip {
        flags |= TWIST_SLIP;
    }
    if o.bad_wheel.is_some() || plc_invalid {
        flags |= TWIST_INVALID;
    }
    let mut covariance = [0.0; 9];
    for (i, c) in covariance.iter_mut().enumerate() {
        *c = o.covariance[(i / 3, i % 3)];
    }
    let finite = [
        o.twist.vx_mps,
        o.twist.vy_mps,
        o.twist.omega_radps,
        o.residual_rms_mps,
    ]
    .iter()
    .chain(covariance.iter())
    .all(|v| v.is_finite());
    if !finite {
        // Never a NaN on the bus: zeros, flagged invalid (a consumer must not use it).
        return OdometryTwist {
            flags: TWIST_INVALID,
            ..Default::default()
        };
    }
    OdometryTwist {
        vx_mps: o.twist.vx_mps,
        vy_mps: o.twist.vy_mps,
        omega_radps: o.twist.omega_radps,
        covariance,
        residual_rms_mps: o.residual_rms_mps,
        flags,
        reserved: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_protocols::plc_telegram::encode;

    fn tel(seq: u32) -> Telegram {
        Telegram {
            seq,
            plc_time_ms: seq * 100,
            speed_mps: [0.5; 4],
            ..Default::default()
        }
    }

    #[test]
    fn every_fault_is_counted_once_and_nothing_invalid_is_accepted() {
        let mut d = PlcDecoder::new(Limits::default());
        let mut accepted = Vec::new();
        let mut push = |d: &mut PlcDecoder, b: &[u8], k: u64| {
            if let Some(a) = d.datagram(b, 1_000_000_000 + k * 100_000_000) {
                accepted.push(a.telegram.seq);
            }
        };
        push(&mut d, &encode(&tel(0)), 0);
        push(&mut d, &encode(&tel(1)), 1);
        push(&mut d, &encode(&tel(1)), 2); // duplicate
        let mut bad = encode(&tel(2));
        bad[25] ^= 4;
        push(&mut d, &bad, 3); // crc
        push(&mut d, &encode(&tel(4)), 4); // 2 and 3 lost... 2 was corrupt, 3 never sent
        push(&mut d, &encode(&tel(3)), 5); // late: reordered
        let mut nan = tel(5);
        nan.speed_mps[1] = f32::NAN;
        push(&mut d, &encode(&nan), 6); // range
        push(&mut d, &encode(&tel(6))[..40], 7); // length
        push(&mut d, b"garbage that is not a telegram", 8); // magic
        push(&mut d, &encode(&tel(7)), 9);
        assert_eq!(accepted, vec![0, 1, 4, 7]);
        let e = d.errors();
        assert_eq!(
            (e.crc, e.duplicate, e.reordered, e.range, e.length, e.magic),
            (1, 1, 1, 1, 1, 1)
        );
        assert_eq!(
            e.lost, 3,
            "2 (corrupt), 5 (NaN), 6 (cut short); 3 came late"
        );
    }

    /// Telegrams every 100 ms of host time, whose PLC clock advances by `plc_step_ms` each.
    fn clocked(d: &mut PlcDecoder, n: u32, plc_step_ms: u32) -> Vec<Accepted> {
        (0..n)
            .filter_map(|k| {
                let t = Telegram {
                    seq: k,
                    plc_time_ms: 5_000 + k * plc_step_ms,
                    ..Default::default()
                };
                d.datagram(&encode(&t), 1_000_000_000 + u64::from(k) * 100_000_000)
            })
            .collect()
    }

    #[test]
    fn a_frozen_plc_clock_is_a_fault_and_telegrams_fall_back_to_reception_time() {
        let mut d = PlcDecoder::new(Limits::default());
        let good = clocked(&mut d, 30, 100);
        assert!(d.clock_fault().is_none());
        assert!(good.iter().all(|a| a.t_event_ns <= a.t_rx_ns));
        let mut d = PlcDecoder::new(Limits::default());
        let got = clocked(&mut d, 80, 0);
        assert_eq!(d.clock_fault(), Some(ClockFault::Frozen));
        assert_eq!(d.errors().clock_frozen, 1, "one episode");
        // Once detected (the third telegram), every event is stamped on reception: never 7 s old.
        assert!(got[3..].iter().all(|a| a.t_event_ns == a.t_rx_ns));
    }

    #[test]
    fn a_drifting_plc_clock_is_detected_and_does_not_carry_events_away() {
        // 90 ms per 100 ms: the mapper alone drifted −588 ms in 6 s.
        let mut d = PlcDecoder::new(Limits::default());
        let got = clocked(&mut d, 100, 90);
        assert_eq!(d.clock_fault(), Some(ClockFault::Drift));
        assert_eq!(d.errors().clock_drift, 1);
        let worst_ms = got
            .iter()
            .map(|a| a.t_rx_ns.abs_diff(a.t_event_ns) as f64 * 1e-6)
            .fold(0.0, f64::max);
        assert!(worst_ms < 400.0, "{worst_ms} ms");
        assert!(got[60..].iter().all(|a| a.t_event_ns == a.t_rx_ns));
        // 0.1 % is a real oscillator's worst, far inside the limit.
        let mut d = PlcDecoder::new(Limits::default());
        clocked(&mut d, 100, 100);
        assert!(d.clock_fault().is_none());
    }

    #[test]
    fn a_tcp_backlog_is_not_stamped_as_fresh() {
        let mut d = PlcDecoder::new(Limits::default());
        let mut bytes = Vec::new();
        for k in 0..50u32 {
            bytes.extend_from_slice(&encode(&tel(k)));
        }
        let mut out = Vec::new();
        d.stream(&bytes, 10_000_000_000, &mut out);
        // Each is stamped earlier by its PLC-time distance from the newest (49): the first
        // 4.9 s before the read, never all at the read's time.
        assert_eq!(out.len(), 50);
        for a in &out {
            let behind = u64::from(49 - a.telegram.seq) * 100_000_000;
            assert_eq!(a.t_rx_ns, 10_000_000_000 - behind);
            assert!(a.t_event_ns <= a.t_rx_ns);
        }
        assert_eq!(d.errors().backlog, 47, "more than 250 ms behind the newest");
    }

    #[test]
    fn twist_comes_from_the_kinematics_and_flags_invalid_odometry() {
        let g = Geometry::rectangle(4.0, 1.6).unwrap();
        let mut t = tel(0);
        let tw = twist(&t, &g, &OdometryConfig::default());
        assert!((tw.vx_mps - 0.5).abs() < 1e-6 && tw.flags == 0);
        t.status = status::ODOMETRY_INVALID;
        assert_eq!(
            twist(&t, &g, &OdometryConfig::default()).flags,
            TWIST_INVALID
        );
    }
}

//! The PLC → PC odometry link (PROTOCOLS.md §3): receivers of the agvloc telegram over UDP or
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
    errors: PlcErrors,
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
            errors: PlcErrors::default(),
            accepted: 0,
        }
    }

    /// What was rejected so far.
    pub fn errors(&self) -> PlcErrors {
        self.errors
    }

    /// Bytes skipped on TCP while hunting for the magic.
    pub fn skipped_bytes(&self) -> u64 {
        self.stream.skipped_bytes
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
            Sequence::Restart => self.errors.restarts += 1,
            Sequence::First => {}
        }
        self.accepted += 1;
        let t_event_ns = self.clock.map(u64::from(t.plc_time_ms), t_rx_ns);
        Some(Accepted {
            telegram: t,
            t_rx_ns,
            t_event_ns,
        })
    }

    /// A new TCP connection: its stream starts afresh (no partial telegram, no sequence past).
    pub fn new_connection(&mut self) {
        self.stream = StreamDecoder::new(self.limits);
        self.tracker.reset();
    }

    /// One UDP datagram, received at `t_rx_ns`.
    pub fn datagram(&mut self, bytes: &[u8], t_rx_ns: u64) -> Option<Accepted> {
        let r = plc_telegram::decode(bytes, &self.limits);
        self.accept(r, t_rx_ns)
    }

    /// TCP bytes received at `t_rx_ns`; accepted telegrams are appended to `out`.
    pub fn stream(&mut self, bytes: &[u8], t_rx_ns: u64, out: &mut Vec<Accepted>) {
        for &b in bytes {
            if let Some(r) = self.stream.push(b) {
                if let Some(a) = self.accept(r, t_rx_ns) {
                    out.push(a);
                }
            }
        }
    }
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
    let mut flags = 0;
    if o.slip {
        flags |= TWIST_SLIP;
    }
    if o.bad_wheel.is_some() || t.status & status::ODOMETRY_INVALID != 0 {
        flags |= TWIST_INVALID;
    }
    let mut covariance = [0.0; 9];
    for (i, c) in covariance.iter_mut().enumerate() {
        *c = o.covariance[(i / 3, i % 3)];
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

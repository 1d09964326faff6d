//! The rotating platform (docs/design.md §1, §3.13): a Pelco-D pan head that holds the camera on the LED
//! target. [`PanHead`] is the driver interface; [`PelcoHead`] drives a real head over any
//! [`Link`]; [`servo::Servo`] decides where it should point.
#![forbid(unsafe_code)]

pub mod servo;

use agvloc_protocols::pelco_d::{self, Axis, Command, Expect, Reply, ReplyDecoder};
use agvloc_serial::{Link, LinkError};
use std::time::{Duration, Instant};

/// Errors of the platform driver.
#[derive(Debug, thiserror::Error)]
pub enum PlatformError {
    /// The head did not answer in time.
    #[error("{port}: no reply to {what} within {timeout_ms} ms")]
    Timeout {
        /// The port.
        port: String,
        /// The command.
        what: &'static str,
        /// The timeout.
        timeout_ms: u64,
    },
    /// The head answered, but not with anything usable.
    #[error("{port}: invalid reply to {what}: {reason}")]
    InvalidReply {
        /// The port.
        port: String,
        /// The command.
        what: &'static str,
        /// What was wrong.
        reason: String,
    },
    /// A move beyond the soft limits was refused before anything was sent.
    #[error("pan {requested_deg:.2}° is outside the soft limits [{min_deg:.2}°, {max_deg:.2}°]")]
    Limit {
        /// The angle asked for.
        requested_deg: f64,
        /// Lower limit.
        min_deg: f64,
        /// Upper limit.
        max_deg: f64,
    },
    /// A speed outside 0..=63 in either direction.
    #[error("pan speed {0} is outside −63..=63")]
    Speed(i32),
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
}

/// Counters of the platform driver.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlatformStats {
    /// Position queries answered.
    pub positions: u64,
    /// Commands sent.
    pub commands: u64,
    /// Acknowledges received.
    pub acks: u64,
    /// Replies that did not come in time.
    pub timeouts: u64,
    /// Replies that came, checksum right, but with an angle outside 0–359.99° (360.00°,
    /// 655.35°): the head's answer is wrong, not late.
    pub invalid_replies: u64,
    /// Reply candidates with a bad checksum.
    pub checksum_errors: u64,
    /// Bytes skipped while looking for a reply.
    pub skipped_bytes: u64,
    /// Nonzero alarm bytes reported by the head.
    pub alarms: u64,
}

/// What a platform driver offers.
pub trait PanHead {
    /// The measured pan angle, degrees in [0, 360).
    fn pan_deg(&mut self) -> Result<f64, PlatformError>;
    /// Starts an absolute move to `deg` (within the soft limits).
    fn goto_deg(&mut self, deg: f64) -> Result<(), PlatformError>;
    /// Turns continuously: positive counter-clockwise (left), −63..=63; 0 stops.
    fn turn(&mut self, speed: i32) -> Result<(), PlatformError>;
    /// Stops all motion.
    fn stop(&mut self) -> Result<(), PlatformError>;
    /// The soft limits, degrees.
    fn limits(&self) -> (f64, f64);
    /// The driver's counters.
    fn stats(&self) -> PlatformStats;
}

/// Whether the head acknowledges commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AckMode {
    /// Wait for an acknowledge; after three that never come, stop waiting for them.
    Auto,
    /// Always wait for an acknowledge.
    Always,
    /// Never wait (heads that do not acknowledge).
    Never,
}

/// Settings of a [`PelcoHead`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadSettings {
    /// Pelco-D address (1 by default).
    pub address: u8,
    /// How long to wait for a reply.
    pub reply_timeout: Duration,
    /// Acknowledge handling.
    pub ack: AckMode,
    /// Soft limits in degrees, `min ≤ max` within [0, 360): no move beyond them is sent.
    pub limits_deg: (f64, f64),
}

impl Default for HeadSettings {
    fn default() -> Self {
        Self {
            address: 1,
            reply_timeout: Duration::from_millis(100),
            ack: AckMode::Auto,
            limits_deg: (0.0, 359.99),
        }
    }
}

/// A Pelco-D head on a link.
pub struct PelcoHead<L: Link> {
    link: L,
    settings: HeadSettings,
    decoder: ReplyDecoder,
    missed_acks: u32,
    acks_seen: bool,
    stats: PlatformStats,
}

impl<L: Link> PelcoHead<L> {
    /// A head on `link`.
    pub fn new(link: L, settings: HeadSettings) -> Self {
        Self {
            link,
            decoder: ReplyDecoder::new(settings.address),
            settings,
            missed_acks: 0,
            acks_seen: false,
            stats: PlatformStats::default(),
        }
    }

    /// The link (for its counters and state).
    pub fn link(&self) -> &L {
        &self.link
    }

    fn send(&mut self, cmd: Command) -> Result<u8, PlatformError> {
        let frame = pelco_d::encode(self.settings.address, cmd).map_err(|e| match e {
            pelco_d::CommandError::Speed(s) => PlatformError::Speed(i32::from(s)),
            pelco_d::CommandError::Position(p) => PlatformError::Limit {
                requested_deg: f64::from(p) / 100.0,
                min_deg: self.settings.limits_deg.0,
                max_deg: self.settings.limits_deg.1,
            },
        })?;
        self.link.discard_input();
        self.link.write_all(&frame)?;
        self.stats.commands += 1;
        Ok(frame[6])
    }

    fn await_reply(&mut self, what: &'static str) -> Result<Option<Reply>, PlatformError> {
        let deadline = Instant::now() + self.settings.reply_timeout;
        let mut buf = [0u8; 64];
        loop {
            let now = Instant::now();
            if now >= deadline {
                self.decoder.expect_nothing();
                self.stats.timeouts += 1;
                self.sync_decoder_stats();
                return Err(PlatformError::Timeout {
                    port: self.link.describe(),
                    what,
                    timeout_ms: self.settings.reply_timeout.as_millis() as u64,
                });
            }
            let n = self.link.read(&mut buf, deadline - now)?;
            for &b in &buf[..n] {
                if let Some(r) = self.decoder.push(b) {
                    self.sync_decoder_stats();
                    return Ok(Some(r));
                }
            }
        }
    }

    fn sync_decoder_stats(&mut self) {
        let s = self.decoder.stats();
        self.stats.checksum_errors = s.checksum_errors;
        self.stats.skipped_bytes = s.skipped_bytes;
    }

    /// Sends a non-query command and handles its acknowledge per the [`AckMode`].
    fn command(&mut self, cmd: Command, what: &'static str) -> Result<(), PlatformError> {
        let cks = self.send(cmd)?;
        let wait = match self.settings.ack {
            AckMode::Never => false,
            AckMode::Always => true,
            AckMode::Auto => self.acks_seen || self.missed_acks < 3,
        };
        if !wait {
            return Ok(());
        }
        self.decoder.expect(Expect::Ack, cks);
        match self.await_reply(what) {
            Ok(Some(Reply::Ack { alarm, .. })) => {
                self.acks_seen = true;
                self.stats.acks += 1;
                if alarm != 0 {
                    self.stats.alarms += 1;
                    tracing::warn!(alarm, "pan head reports an alarm");
                }
                Ok(())
            }
            Ok(_) => Ok(()),
            Err(PlatformError::Timeout { .. })
                if self.settings.ack == AckMode::Auto && !self.acks_seen =>
            {
                // A head that does not acknowledge: after three misses, stop waiting.
                self.missed_acks += 1;
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    fn check_limits(&self, deg: f64) -> Result<(), PlatformError> {
        let (min, max) = self.settings.limits_deg;
        if !deg.is_finite() || deg < min || deg > max {
            return Err(PlatformError::Limit {
                requested_deg: deg,
                min_deg: min,
                max_deg: max,
            });
        }
        Ok(())
    }
}

impl<L: Link> PanHead for PelcoHead<L> {
    fn pan_deg(&mut self) -> Result<f64, PlatformError> {
        let cks = self.send(Command::QueryPan)?;
        self.decoder.expect(Expect::Position(Axis::Pan), cks);
        match self.await_reply("pan query")? {
            Some(Reply::Position {
                axis: Axis::Pan,
                hundredths,
                ..
            }) if hundredths < 36_000 => {
                self.stats.positions += 1;
                Ok(f64::from(hundredths) / 100.0)
            }
            Some(Reply::Position { hundredths, .. }) => {
                self.stats.invalid_replies += 1;
                Err(PlatformError::InvalidReply {
                    port: self.link.describe(),
                    what: "pan query",
                    reason: format!(
                        "angle {:.2}° is outside 0–359.99°",
                        f64::from(hundredths) / 100.0
                    ),
                })
            }
            _ => {
                self.stats.invalid_replies += 1;
                Err(PlatformError::InvalidReply {
                    port: self.link.describe(),
                    what: "pan query",
                    reason: "the reply is not a pan position".to_owned(),
                })
            }
        }
    }

    fn goto_deg(&mut self, deg: f64) -> Result<(), PlatformError> {
        self.check_limits(deg)?;
        let hundredths = (deg * 100.0).round() as u16;
        self.command(Command::SetPan { hundredths }, "set pan")
    }

    fn turn(&mut self, speed: i32) -> Result<(), PlatformError> {
        if !(-63..=63).contains(&speed) {
            return Err(PlatformError::Speed(speed));
        }
        let cmd = match speed {
            0 => Command::Stop,
            s if s > 0 => Command::PanLeft { speed: s as u8 },
            s => Command::PanRight { speed: (-s) as u8 },
        };
        self.command(cmd, "pan at speed")
    }

    fn stop(&mut self) -> Result<(), PlatformError> {
        self.command(Command::Stop, "stop")
    }

    fn limits(&self) -> (f64, f64) {
        self.settings.limits_deg
    }

    fn stats(&self) -> PlatformStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_mocks::faults::{Fault, FaultPlan};
    use agvloc_mocks::platform::{HeadConfig, SimHead};
    use agvloc_mocks::serial_device::SerialDevice;
    use agvloc_serial::MemoryLink;

    /// Runs a simulated head on the other end of an in-memory link.
    fn head(
        config: HeadConfig,
        settings: HeadSettings,
    ) -> (PelcoHead<MemoryLink>, std::thread::JoinHandle<SimHead>) {
        let (a, mut b) = MemoryLink::pair();
        let sim = std::thread::spawn(move || {
            let mut sim = SimHead::new(config);
            let mut buf = [0u8; 256];
            let mut out = Vec::new();
            while let Ok(n) = b.read(&mut buf, Duration::from_millis(20)) {
                out.clear();
                sim.on_bytes(&buf[..n], Instant::now(), &mut out);
                if !out.is_empty() && b.write_all(&out).is_err() {
                    break;
                }
            }
            sim
        });
        (PelcoHead::new(a, settings), sim)
    }

    fn generous() -> HeadSettings {
        // A watchdog, not a timing assertion: the simulated head answers at once.
        HeadSettings {
            reply_timeout: Duration::from_secs(5),
            ..Default::default()
        }
    }

    #[test]
    fn goto_then_query_reports_the_angle_to_a_hundredth() {
        let (mut h, sim) = head(
            HeadConfig {
                goto_speed_dps: 1e9,
                ..Default::default()
            },
            generous(),
        );
        h.goto_deg(123.45).unwrap();
        assert_eq!(h.pan_deg().unwrap(), 123.45);
        h.turn(-20).unwrap();
        h.stop().unwrap();
        assert_eq!(h.stats().acks, 3);
        drop(h);
        let sim = sim.join().unwrap();
        assert_eq!(
            sim.commands,
            vec![
                Command::SetPan { hundredths: 12_345 },
                Command::QueryPan,
                Command::PanRight { speed: 20 },
                Command::Stop
            ]
        );
    }

    #[test]
    fn moves_beyond_the_soft_limits_are_never_sent() {
        let settings = HeadSettings {
            limits_deg: (10.0, 200.0),
            ..generous()
        };
        let (mut h, sim) = head(HeadConfig::default(), settings);
        assert!(matches!(
            h.goto_deg(200.01),
            Err(PlatformError::Limit { .. })
        ));
        assert!(matches!(
            h.goto_deg(f64::NAN),
            Err(PlatformError::Limit { .. })
        ));
        assert!(matches!(h.turn(64), Err(PlatformError::Speed(64))));
        drop(h);
        assert!(sim.join().unwrap().commands.is_empty());
    }

    #[test]
    fn a_head_that_never_acknowledges_is_recognised() {
        let settings = HeadSettings {
            reply_timeout: Duration::from_millis(30),
            ..Default::default()
        };
        let (mut h, sim) = head(
            HeadConfig {
                acks: false,
                goto_speed_dps: 1e9,
                ..Default::default()
            },
            settings,
        );
        for _ in 0..5 {
            h.goto_deg(45.0).unwrap();
        }
        assert_eq!(h.stats().timeouts, 3, "three misses, then it stops waiting");
        h.settings.reply_timeout = Duration::from_secs(5);
        assert_eq!(h.pan_deg().unwrap(), 45.0);
        drop(h);
        sim.join().unwrap();
    }

    #[test]
    fn an_angle_out_of_range_is_an_invalid_reply_not_a_timeout() {
        // A head answering 360.00° and 655.35°: well-formed, checksum right, angle impossible.
        let (a, mut b) = MemoryLink::pair();
        let sim = std::thread::spawn(move || {
            let mut buf = [0u8; 64];
            for hundredths in [36_000u16, 65_535] {
                // Wait for the query, then answer it.
                while b.read(&mut buf, Duration::from_millis(20)).unwrap_or(0) == 0 {}
                let [hi, lo] = hundredths.to_be_bytes();
                let cks = (1u16 + 0x59 + u16::from(hi) + u16::from(lo)) as u8;
                b.write_all(&[0xFF, 0x01, 0x00, 0x59, hi, lo, cks]).unwrap();
            }
            b
        });
        let mut h = PelcoHead::new(a, generous());
        for _ in 0..2 {
            let e = h.pan_deg().unwrap_err();
            assert!(matches!(e, PlatformError::InvalidReply { .. }), "{e}");
        }
        assert_eq!((h.stats().invalid_replies, h.stats().timeouts), (2, 0));
        drop(h);
        sim.join().unwrap();
    }

    #[test]
    fn a_frozen_head_gives_timeouts_never_an_angle() {
        let settings = HeadSettings {
            reply_timeout: Duration::from_millis(50),
            ack: AckMode::Never,
            ..Default::default()
        };
        let config = HeadConfig {
            freeze_after: Some(2),
            ..Default::default()
        };
        let (mut h, sim) = head(config, settings);
        h.settings.reply_timeout = Duration::from_secs(5); // answered queries: no hurry
        assert_eq!(h.pan_deg().unwrap(), 0.0);
        assert_eq!(h.pan_deg().unwrap(), 0.0);
        h.settings.reply_timeout = Duration::from_millis(50); // the frozen ones cost a timeout
        for _ in 0..3 {
            assert!(matches!(h.pan_deg(), Err(PlatformError::Timeout { .. })));
        }
        assert_eq!((h.stats().positions, h.stats().timeouts), (2, 3));
        drop(h);
        sim.join().unwrap();
    }

    #[test]
    fn corrupt_and_garbled_replies_are_counted_and_never_taken_for_angles() {
        let faults = FaultPlan::none()
            .at(1, Fault::Corrupt)
            .at(2, Fault::Garbage)
            .at(3, Fault::Truncate);
        // Long enough that an answered query never times out on a loaded machine; the lost
        // replies cost one timeout each.
        let settings = HeadSettings {
            reply_timeout: Duration::from_secs(1),
            ack: AckMode::Never,
            ..Default::default()
        };
        let (mut h, sim) = head(
            HeadConfig {
                faults,
                ..Default::default()
            },
            settings,
        );
        let mut got = Vec::new();
        for _ in 0..6 {
            got.push(h.pan_deg().ok());
        }
        // Reply 1 is corrupt (lost); 2 comes after garbage (fine); 3 is cut short (lost).
        assert_eq!(
            got,
            vec![Some(0.0), None, Some(0.0), None, Some(0.0), Some(0.0)]
        );
        assert_eq!(h.stats().timeouts, 2);
        assert_eq!(h.stats().checksum_errors, 1);
        assert!(h.stats().skipped_bytes > 0);
        drop(h);
        sim.join().unwrap();
    }
}

//! A simulated rotating platform: a Pelco-D pan head with the extended absolute-position
//! commands, moving at a finite speed and reporting its angle in 0.01° steps (the paper's
//! platform: 0.01° accuracy).

use crate::faults::{Fault, FaultPlan};
use crate::serial_device::SerialDevice;
use agvloc_protocols::pelco_d::{Axis, Command, CommandDecoder, Reply};
use std::time::Instant;

/// Settings of the simulated head.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    /// Pelco-D address.
    pub address: u8,
    /// Whether it answers non-query commands with a general acknowledge.
    pub acks: bool,
    /// Speed of absolute moves, deg/s.
    pub goto_speed_dps: f64,
    /// Speed at pan speed 0x3F, deg/s (lower speeds scale linearly).
    pub max_pan_speed_dps: f64,
    /// Faults on its replies, by reply index.
    pub faults: FaultPlan,
    /// After this many replies the head answers nothing more (a frozen device).
    pub freeze_after: Option<u64>,
}

impl Default for HeadConfig {
    fn default() -> Self {
        Self {
            address: 1,
            acks: true,
            goto_speed_dps: 30.0,
            max_pan_speed_dps: 30.0,
            faults: FaultPlan::none(),
            freeze_after: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Still,
    Goto { target_deg: f64 },
    Turn { dps: f64 },
}

/// The simulated head's state.
#[derive(Debug, Clone)]
pub struct SimHead {
    config: HeadConfig,
    decoder: CommandDecoder,
    pan_deg: f64,
    motion: Motion,
    last: Option<Instant>,
    replies: u64,
    /// Commands received, in order.
    pub commands: Vec<Command>,
    /// When true the head answers nothing (a frozen device).
    pub frozen: bool,
}

impl SimHead {
    /// A head at 0°.
    pub fn new(config: HeadConfig) -> Self {
        Self {
            config,
            decoder: CommandDecoder::default(),
            pan_deg: 0.0,
            motion: Motion::Still,
            last: None,
            replies: 0,
            commands: Vec::new(),
            frozen: false,
        }
    }

    /// The true pan angle, degrees in [0, 360).
    pub fn pan_deg(&self) -> f64 {
        self.pan_deg
    }

    /// The true pan angle at `now` (the head moved on since its last command), degrees in
    /// [0, 360).
    pub fn pan_deg_at(&mut self, now: Instant) -> f64 {
        self.advance(now);
        self.pan_deg
    }

    /// Puts the head at `deg` at once (a test's starting point).
    pub fn set_pan_deg(&mut self, deg: f64) {
        self.pan_deg = deg.rem_euclid(360.0);
    }

    fn advance(&mut self, now: Instant) {
        // A time before the last one (two threads reading the head) moves nothing, and is not
        // kept: the head never integrates a span twice.
        if self.last.is_some_and(|l| now < l) {
            return;
        }
        let dt = self
            .last
            .map_or(0.0, |l| now.duration_since(l).as_secs_f64());
        self.last = Some(now);
        match self.motion {
            Motion::Still => {}
            Motion::Goto { target_deg } => {
                // The short way round, at the move speed.
                let err = (target_deg - self.pan_deg + 540.0).rem_euclid(360.0) - 180.0;
                let step = self.config.goto_speed_dps * dt;
                if err.abs() <= step {
                    self.pan_deg = target_deg;
                    self.motion = Motion::Still;
                } else {
                    self.pan_deg = (self.pan_deg + step * err.signum()).rem_euclid(360.0);
                }
            }
            Motion::Turn { dps } => self.pan_deg = (self.pan_deg + dps * dt).rem_euclid(360.0),
        }
    }

    fn reply(&mut self, r: Reply, cks: u8, out: &mut Vec<u8>) {
        let index = self.replies;
        self.replies += 1;
        let mut b = [0u8; 7];
        let n = r.encode(cks, &mut b);
        match self.config.faults.fault(index) {
            None | Some(Fault::Reorder) | Some(Fault::OutOfRange) => out.extend_from_slice(&b[..n]),
            Some(Fault::Drop) => {}
            Some(Fault::Duplicate) => {
                out.extend_from_slice(&b[..n]);
                out.extend_from_slice(&b[..n]);
            }
            Some(Fault::Corrupt) => {
                b[n - 1] ^= 0x01;
                out.extend_from_slice(&b[..n]);
            }
            Some(Fault::Garbage) => {
                out.extend_from_slice(&[0x00, 0xFF, 0x37, 0xFF, 0x01, 0x00]);
                out.extend_from_slice(&b[..n]);
            }
            Some(Fault::Truncate) => out.extend_from_slice(&b[..n / 2]),
            Some(Fault::BadMagic) => {
                b[0] = 0xFE;
                out.extend_from_slice(&b[..n]);
            }
        }
    }
}

impl SerialDevice for SimHead {
    fn on_bytes(&mut self, bytes: &[u8], now: Instant, out: &mut Vec<u8>) {
        self.advance(now);
        for &byte in bytes {
            let Some((addr, cmd, cks)) = self.decoder.push(byte) else {
                continue;
            };
            if self.config.freeze_after.is_some_and(|n| self.replies >= n) {
                self.frozen = true;
            }
            if addr != self.config.address || self.frozen {
                continue;
            }
            self.commands.push(cmd);
            let unit = self.config.max_pan_speed_dps / 63.0;
            match cmd {
                Command::QueryPan => {
                    let hundredths = ((self.pan_deg * 100.0).round() as u16) % 36_000;
                    self.reply(
                        Reply::Position {
                            address: addr,
                            axis: Axis::Pan,
                            hundredths,
                        },
                        cks,
                        out,
                    );
                    continue;
                }
                Command::QueryTilt => {
                    self.reply(
                        Reply::Position {
                            address: addr,
                            axis: Axis::Tilt,
                            hundredths: 0,
                        },
                        cks,
                        out,
                    );
                    continue;
                }
                Command::SetPan { hundredths } => {
                    self.motion = Motion::Goto {
                        target_deg: f64::from(hundredths) / 100.0,
                    }
                }
                Command::PanLeft { speed } => {
                    self.motion = Motion::Turn {
                        dps: f64::from(speed) * unit,
                    }
                }
                Command::PanRight { speed } => {
                    self.motion = Motion::Turn {
                        dps: -f64::from(speed) * unit,
                    }
                }
                Command::Stop => self.motion = Motion::Still,
                Command::SetZero => self.pan_deg = 0.0,
                Command::RemoteReset => {
                    self.motion = Motion::Still;
                }
            }
            if self.config.acks {
                self.reply(
                    Reply::Ack {
                        address: addr,
                        alarm: 0,
                    },
                    cks,
                    out,
                );
            }
        }
    }

    fn tick(&mut self, now: Instant, _out: &mut Vec<u8>) {
        self.advance(now);
    }
}

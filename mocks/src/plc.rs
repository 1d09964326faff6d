//! A simulated PLC: odometry telegrams from a body twist (through the inverse four-wheel-steering
//! kinematics), sent over UDP or TCP at the PLC's cycle, with faults injected by index.

use crate::faults::{Fault, FaultPlan};
use agvloc_fusion::kinematics::{Geometry, Twist};
use agvloc_protocols::plc_telegram::{encode, mode, Telegram, LEN};
use std::io::Write;
use std::net::{SocketAddr, TcpStream, UdpSocket};
use std::time::Duration;

/// A simulated PLC.
#[derive(Debug, Clone)]
pub struct SimPlc {
    geometry: Geometry,
    faults: FaultPlan,
    /// Milliseconds between telegrams (the PLC cycle).
    pub cycle_ms: u32,
    /// PLC timer at telegram 0.
    pub start_ms: u32,
    /// Sequence number of telegram 0.
    pub start_seq: u32,
    held: Option<[u8; LEN]>,
}

/// What a fault made of one telegram: the chunks to send for it.
pub type Chunks = Vec<Vec<u8>>;

impl SimPlc {
    /// A PLC of this geometry with these faults, 100 ms cycle.
    pub fn new(geometry: Geometry, faults: FaultPlan) -> Self {
        Self {
            geometry,
            faults,
            cycle_ms: 100,
            start_ms: 5_000,
            start_seq: 0,
            held: None,
        }
    }

    /// Telegram `index` for a vehicle moving with `twist`.
    pub fn telegram(&self, index: u64, twist: Twist) -> Telegram {
        let cmds = self.geometry.wheel_commands(twist);
        let moving = twist.vx_mps != 0.0 || twist.vy_mps != 0.0 || twist.omega_radps != 0.0;
        Telegram {
            seq: self.start_seq.wrapping_add(index as u32),
            plc_time_ms: self
                .start_ms
                .wrapping_add((index as u32).wrapping_mul(self.cycle_ms)),
            mode: if moving {
                mode::STEER
            } else {
                mode::STANDSTILL
            },
            status: 0,
            steer_deg: cmds.map(|c| c.0.to_degrees() as f32),
            speed_mps: cmds.map(|c| c.1 as f32),
        }
    }

    /// The bytes to send for telegram `index` (after its fault, if any). `stream` is true for
    /// TCP, where garbage and truncation are bytes in the stream rather than datagrams.
    pub fn chunks(&mut self, index: u64, twist: Twist, stream: bool) -> Chunks {
        let t = self.telegram(index, twist);
        let mut bytes = encode(&t);
        let mut out: Chunks = Vec::new();
        match self.faults.fault(index) {
            None => out.push(bytes.to_vec()),
            Some(Fault::Drop) => {}
            Some(Fault::Duplicate) => {
                out.push(bytes.to_vec());
                out.push(bytes.to_vec());
            }
            Some(Fault::Corrupt) => {
                bytes[30] ^= 0x10; // after the CRC was computed
                out.push(bytes.to_vec());
            }
            Some(Fault::Reorder) => {
                // Held back and sent after the next telegram.
                self.held = Some(bytes);
                return out;
            }
            Some(Fault::Garbage) => {
                let junk = b"AGV\x00\xFFnoise AGVO\x00".to_vec();
                if stream {
                    let mut c = junk;
                    c.extend_from_slice(&bytes);
                    out.push(c);
                } else {
                    out.push(junk);
                    out.push(bytes.to_vec());
                }
            }
            Some(Fault::Truncate) => out.push(bytes[..40].to_vec()),
            Some(Fault::OutOfRange) => {
                let mut bad = t;
                bad.speed_mps[2] = f32::NAN;
                out.push(encode(&bad).to_vec());
            }
            Some(Fault::BadMagic) => {
                bytes[0] = b'X';
                out.push(bytes.to_vec());
            }
        }
        if let Some(h) = self.held.take() {
            out.push(h.to_vec());
        }
        out
    }
}

impl SimPlc {
    /// Sends telegrams 0..`count` through `send`, telegram i carrying `twist(i)`, `period`
    /// apart (zero: as fast as the link takes them). Returns the chunks sent.
    fn send_all(
        &mut self,
        count: u64,
        twist: &dyn Fn(u64) -> Twist,
        period: Duration,
        stream: bool,
        mut send: impl FnMut(&[u8]) -> std::io::Result<()>,
    ) -> std::io::Result<u64> {
        let mut sent = 0;
        for i in 0..count {
            for c in self.chunks(i, twist(i), stream) {
                send(&c)?;
                sent += 1;
            }
            if !period.is_zero() {
                std::thread::sleep(period);
            }
        }
        Ok(sent)
    }
}

/// Sends `count` telegrams as UDP datagrams to `to`, telegram i carrying `twist(i)` (a constant
/// twist, or the world simulator's truth at i × the PLC cycle), `period` apart (zero: as fast as
/// the socket takes them).
pub fn send_udp(
    plc: &mut SimPlc,
    to: SocketAddr,
    count: u64,
    twist: &dyn Fn(u64) -> Twist,
    period: Duration,
    stop: &dyn Fn() -> bool,
) -> std::io::Result<u64> {
    let local = if to.is_ipv6() {
        SocketAddr::from((std::net::Ipv6Addr::LOCALHOST, 0))
    } else {
        SocketAddr::from((std::net::Ipv4Addr::LOCALHOST, 0))
    };
    let socket = UdpSocket::bind(local)?;
    stoppable(
        stop,
        |send| plc.send_all(count, twist, period, false, send),
        |c| socket.send_to(c, to).map(|_| ()),
    )
}

/// Connects to `to` and streams `count` telegrams, telegram i carrying `twist(i)`, `period`
/// apart; ends early (with what was sent) once `stop()` says so.
pub fn send_tcp(
    plc: &mut SimPlc,
    to: SocketAddr,
    count: u64,
    twist: &dyn Fn(u64) -> Twist,
    period: Duration,
    stop: &dyn Fn() -> bool,
) -> std::io::Result<u64> {
    let mut s = TcpStream::connect(to)?;
    s.set_nodelay(true)?;
    let sent = stoppable(
        stop,
        |send| plc.send_all(count, twist, period, true, send),
        |c| s.write_all(c),
    )?;
    s.flush()?;
    Ok(sent)
}

/// Runs `run` with a sender that refuses once `stop()` says so; a refusal ends the run with
/// the chunks sent until then.
fn stoppable(
    stop: &dyn Fn() -> bool,
    run: impl FnOnce(&mut dyn FnMut(&[u8]) -> std::io::Result<()>) -> std::io::Result<u64>,
    mut send: impl FnMut(&[u8]) -> std::io::Result<()>,
) -> std::io::Result<u64> {
    let mut sent = 0u64;
    let mut guarded = |c: &[u8]| {
        if stop() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::Interrupted,
                "stopped",
            ));
        }
        send(c)?;
        sent += 1;
        Ok(())
    };
    match run(&mut guarded) {
        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(sent),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_protocols::plc_telegram::{decode, Limits};

    #[test]
    fn telegrams_carry_the_inverse_kinematics_of_the_twist() {
        let g = Geometry::rectangle(4.0, 1.6).unwrap();
        let plc = SimPlc::new(g, FaultPlan::none());
        let twist = Twist {
            vx_mps: 0.3,
            vy_mps: 0.0,
            omega_radps: 0.05,
        };
        let t = decode(&encode(&plc.telegram(3, twist)), &Limits::default()).unwrap();
        assert_eq!(t.seq, 3);
        assert_eq!(t.plc_time_ms, 5_300);
        let cmds = g.wheel_commands(twist);
        assert_eq!(t.speed_mps[0], cmds[0].1 as f32);
        assert_eq!(t.steer_deg[3], cmds[3].0.to_degrees() as f32);
    }

    #[test]
    fn reorder_sends_the_held_telegram_after_the_next() {
        let g = Geometry::rectangle(4.0, 1.6).unwrap();
        let mut plc = SimPlc::new(g, FaultPlan::none().at(1, Fault::Reorder));
        let seqs: Vec<u32> = (0..3)
            .flat_map(|i| plc.chunks(i, Twist::default(), false))
            .map(|c| decode(&c, &Limits::default()).unwrap().seq)
            .collect();
        assert_eq!(seqs, vec![0, 2, 1]);
    }
}

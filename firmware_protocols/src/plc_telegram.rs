//! The agvloc odometry telegram, version 1 (docs/protocols.md §3): 64 bytes, big-endian S7 types,
//! sent by the PLC every 100 ms as a UDP datagram or back-to-back over TCP.

/// Telegram length in bytes.
pub const LEN: usize = 64;
/// The magic at offset 0.
pub const MAGIC: [u8; 4] = *b"AGVO";
/// The telegram version this codec speaks.
pub const VERSION: u16 = 1;

/// Drive modes (offset 16).
pub mod mode {
    /// Standing still.
    pub const STANDSTILL: u16 = 0;
    /// Steering (Ackermann-like on four wheels).
    pub const STEER: u16 = 1;
    /// Crab: all wheels parallel.
    pub const CRAB: u16 = 2;
    /// Rotate in place.
    pub const ROTATE: u16 = 3;
    /// Manual.
    pub const MANUAL: u16 = 4;
}

/// Status bits (offset 18).
pub mod status {
    /// Emergency stop.
    pub const EMERGENCY_STOP: u16 = 1 << 0;
    /// Drive fault.
    pub const DRIVE_FAULT: u16 = 1 << 1;
    /// Brakes applied.
    pub const BRAKES: u16 = 1 << 2;
    /// Manual override.
    pub const MANUAL_OVERRIDE: u16 = 1 << 3;
    /// The PLC marks its odometry invalid.
    pub const ODOMETRY_INVALID: u16 = 1 << 4;
}

/// One telegram's content.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Telegram {
    /// Sequence number, +1 per telegram, wraps.
    pub seq: u32,
    /// The PLC's free-running millisecond timer.
    pub plc_time_ms: u32,
    /// Drive mode ([`mode`]).
    pub mode: u16,
    /// Status bits ([`status`]).
    pub status: u16,
    /// Steering angles FL, FR, RL, RR, degrees, counter-clockwise seen from above.
    pub steer_deg: [f32; 4],
    /// Wheel speeds FL, FR, RL, RR along each wheel's heading, m/s.
    pub speed_mps: [f32; 4],
}

/// Plausibility limits of the receiver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest |steering angle|, degrees.
    pub max_steer_deg: f32,
    /// Largest |wheel speed|, m/s.
    pub max_speed_mps: f32,
}

impl Default for Limits {
    /// docs/protocols.md §3's defaults: 180°, 5 m/s.
    fn default() -> Self {
        Self {
            max_steer_deg: 180.0,
            max_speed_mps: 5.0,
        }
    }
}

/// Why a telegram was rejected. Each is counted separately by the receiver.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TelegramError {
    /// Not 64 bytes (a datagram), or a length field other than 64.
    #[error("telegram length {0} bytes, expected 64")]
    Length(usize),
    /// The first four bytes are not `AGVO`.
    #[error("bad magic {0:02x?}, expected 41 47 56 4f (AGVO)")]
    Magic([u8; 4]),
    /// A version this receiver does not speak.
    #[error("telegram version {0}, this receiver speaks version 1")]
    Version(u16),
    /// The CRC-32 of bytes 0–59 does not match bytes 60–63.
    #[error("CRC mismatch: telegram says {sent:#010x}, bytes give {computed:#010x}")]
    Crc {
        /// CRC in the telegram.
        sent: u32,
        /// CRC computed.
        computed: u32,
    },
    /// A steering angle or speed is NaN, infinite or beyond the limits.
    #[error("wheel {wheel} {what} {value} is out of range")]
    Range {
        /// 0 FL, 1 FR, 2 RL, 3 RR.
        wheel: usize,
        /// "steering angle" or "speed".
        what: &'static str,
        /// The value.
        value: f32,
    },
}

/// Encodes `t` (the PLC's side, and the simulated PLC's).
pub fn encode(t: &Telegram) -> [u8; LEN] {
    let mut b = [0u8; LEN];
    b[0..4].copy_from_slice(&MAGIC);
    b[4..6].copy_from_slice(&VERSION.to_be_bytes());
    b[6..8].copy_from_slice(&(LEN as u16).to_be_bytes());
    b[8..12].copy_from_slice(&t.seq.to_be_bytes());
    b[12..16].copy_from_slice(&t.plc_time_ms.to_be_bytes());
    b[16..18].copy_from_slice(&t.mode.to_be_bytes());
    b[18..20].copy_from_slice(&t.status.to_be_bytes());
    for i in 0..4 {
        b[20 + 4 * i..24 + 4 * i].copy_from_slice(&t.steer_deg[i].to_be_bytes());
        b[36 + 4 * i..40 + 4 * i].copy_from_slice(&t.speed_mps[i].to_be_bytes());
    }
    let crc = crc32fast::hash(&b[..60]);
    b[60..64].copy_from_slice(&crc.to_be_bytes());
    b
}

fn be_u16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}
fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Decodes one telegram (a whole datagram), checking magic, version, length, CRC and the
/// ranges of every value.
pub fn decode(bytes: &[u8], limits: &Limits) -> Result<Telegram, TelegramError> {
    if bytes.len() < 4 || bytes[0..4] != MAGIC {
        let mut m = [0u8; 4];
        let n = bytes.len().min(4);
        m[..n].copy_from_slice(&bytes[..n]);
        return Err(TelegramError::Magic(m));
    }
    if bytes.len() != LEN {
        return Err(TelegramError::Length(bytes.len()));
    }
    let version = be_u16(bytes, 4);
    if version != VERSION {
        return Err(TelegramError::Version(version));
    }
    let len = be_u16(bytes, 6) as usize;
    if len != LEN {
        return Err(TelegramError::Length(len));
    }
    let sent = be_u32(bytes, 60);
    let computed = crc32fast::hash(&bytes[..60]);
    if sent != computed {
        return Err(TelegramError::Crc { sent, computed });
    }
    let mut t = Telegram {
        seq: be_u32(bytes, 8),
        plc_time_ms: be_u32(bytes, 12),
        mode: be_u16(bytes, 16),
        status: be_u16(bytes, 18),
        ..Default::default()
    };
    for i in 0..4 {
        let steer = f32::from_bits(be_u32(bytes, 20 + 4 * i));
        let speed = f32::from_bits(be_u32(bytes, 36 + 4 * i));
        if !steer.is_finite() || steer.abs() > limits.max_steer_deg {
            return Err(TelegramError::Range {
                wheel: i,
                what: "steering angle",
                value: steer,
            });
        }
        if !speed.is_finite() || speed.abs() > limits.max_speed_mps {
            return Err(TelegramError::Range {
                wheel: i,
                what: "speed",
                value: speed,
            });
        }
        t.steer_deg[i] = steer;
        t.speed_mps[i] = speed;
    }
    Ok(t)
}

/// Splits a TCP byte stream into telegrams, resynchronising on the magic after a bad one.
#[derive(Debug, Clone)]
pub struct StreamDecoder {
    buf: [u8; LEN],
    len: usize,
    limits: Limits,
    /// Bytes skipped while searching for the magic.
    pub skipped_bytes: u64,
}

impl StreamDecoder {
    /// A decoder with `limits`.
    pub fn new(limits: Limits) -> Self {
        Self {
            buf: [0; LEN],
            len: 0,
            limits,
            skipped_bytes: 0,
        }
    }

    /// Appends `byte` to the candidate telegram, restarting it when the magic breaks (the
    /// magic has no self-overlap, so restarting at the current byte loses no start).
    fn take(&mut self, byte: u8) {
        if self.len < 4 && byte != MAGIC[self.len] {
            self.skipped_bytes += self.len as u64;
            self.len = 0;
            if byte != MAGIC[0] {
                self.skipped_bytes += 1;
                return;
            }
        }
        self.buf[self.len] = byte;
        self.len += 1;
    }

    /// Feeds one byte; returns a decoded telegram, or why a candidate was rejected, when 64
    /// bytes starting with the magic are complete.
    pub fn push(&mut self, byte: u8) -> Option<Result<Telegram, TelegramError>> {
        self.take(byte);
        if self.len < LEN {
            return None;
        }
        let frame = self.buf;
        self.len = 0;
        let result = decode(&frame, &self.limits);
        if result.is_err() {
            // The next telegram may start inside the bad one: search its last 63 bytes again
            // (fewer than a telegram, so this cannot complete one).
            self.skipped_bytes += 1;
            for &b in &frame[1..] {
                self.take(b);
            }
        }
        Some(result)
    }
}

/// How a telegram's sequence number relates to the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sequence {
    /// The first telegram seen.
    First,
    /// The next one, after `lost` missing ones (0 = none).
    InOrder {
        /// Telegrams missing before this one.
        lost: u32,
    },
    /// The same sequence number as the last accepted one.
    Duplicate,
    /// A little older than the last accepted one (within [`SequenceTracker::LATE_WINDOW`]):
    /// arrived late.
    Reordered,
    /// A jump forwards beyond [`SequenceTracker::LOSS_WINDOW`], or backwards beyond the late
    /// window: the PLC restarted; tracking starts again from this telegram.
    Restart,
}

/// Tracks sequence numbers (with wrap) to classify lost, duplicated and reordered telegrams.
#[derive(Debug, Clone, Copy, Default)]
pub struct SequenceTracker {
    last: Option<u32>,
}

impl SequenceTracker {
    /// A forward gap up to this many telegrams is loss (100 s at 10 Hz); beyond, a restart.
    pub const LOSS_WINDOW: u32 = 1000;
    /// A telegram up to this many behind the last is late (1 s at 10 Hz: no network holds a
    /// datagram longer); further behind, the PLC restarted its count.
    pub const LATE_WINDOW: u32 = 10;

    /// Forgets the past: the next telegram is `First` (a new connection, a new stream).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Classifies `seq`; only `First`, `InOrder` and `Restart` telegrams should be used.
    pub fn classify(&mut self, seq: u32) -> Sequence {
        let Some(last) = self.last else {
            self.last = Some(seq);
            return Sequence::First;
        };
        let ahead = seq.wrapping_sub(last);
        let behind = last.wrapping_sub(seq);
        if ahead == 0 {
            Sequence::Duplicate
        } else if ahead <= Self::LOSS_WINDOW {
            self.last = Some(seq);
            Sequence::InOrder { lost: ahead - 1 }
        } else if behind <= Self::LATE_WINDOW {
            Sequence::Reordered
        } else {
            self.last = Some(seq);
            Sequence::Restart
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample() -> Telegram {
        Telegram {
            seq: 0x0102_0304,
            plc_time_ms: 123_456,
            mode: mode::STEER,
            status: status::BRAKES,
            steer_deg: [10.5, -10.5, 0.25, -0.25],
            speed_mps: [0.5, 0.5, -0.75, 1.0],
        }
    }

    /// Byte positions and the CRC convention of docs/protocols.md §3, checked against an
    /// independent CRC-32 (zlib's, by the standard bitwise algorithm).
    #[test]
    fn layout_follows_the_protocol_document() {
        let b = encode(&sample());
        assert_eq!(&b[0..4], &[0x41, 0x47, 0x56, 0x4F]);
        assert_eq!(&b[4..8], &[0, 1, 0, 64]);
        assert_eq!(&b[8..12], &[1, 2, 3, 4]);
        assert_eq!(&b[16..20], &[0, 1, 0, 4]);
        assert_eq!(&b[20..24], &10.5f32.to_be_bytes());
        assert_eq!(&b[44..48], &(-0.75f32).to_be_bytes());
        assert_eq!(&b[52..60], &[0; 8]);
        let mut crc = 0xFFFF_FFFFu32;
        for &byte in &b[..60] {
            crc ^= u32::from(byte);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        assert_eq!(&b[60..64], &(!crc).to_be_bytes());
        // zlib's check value: crc32("123456789") = 0xCBF43926.
        assert_eq!(crc32fast::hash(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn every_check_rejects_with_its_own_error() {
        let l = Limits::default();
        let good = encode(&sample());
        assert_eq!(decode(&good, &l), Ok(sample()));
        assert!(matches!(
            decode(&good[..63], &l),
            Err(TelegramError::Length(63))
        ));
        let mut b = good;
        b[0] = b'X';
        assert!(matches!(decode(&b, &l), Err(TelegramError::Magic(_))));
        let mut b = good;
        b[5] = 2;
        assert!(matches!(decode(&b, &l), Err(TelegramError::Version(2))));
        let mut b = good;
        b[30] ^= 0x01;
        assert!(matches!(decode(&b, &l), Err(TelegramError::Crc { .. })));
        for (wheel, value) in [(1, f32::NAN), (2, f32::INFINITY), (3, 181.0)] {
            let mut t = sample();
            t.steer_deg[wheel] = value;
            assert!(matches!(
                decode(&encode(&t), &l),
                Err(TelegramError::Range { wheel: w, what: "steering angle", .. }) if w == wheel
            ));
        }
        let mut t = sample();
        t.speed_mps[0] = -5.5;
        assert!(matches!(
            decode(&encode(&t), &l),
            Err(TelegramError::Range {
                wheel: 0,
                what: "speed",
                ..
            })
        ));
    }

    #[test]
    fn stream_resynchronises_after_garbage_and_a_corrupt_telegram() {
        let mut stream = b"AGV garbage AG".to_vec();
        let mut bad = encode(&sample());
        bad[40] ^= 0xFF;
        stream.extend_from_slice(&bad[..50]); // cut short, then a whole one follows
        let mut t2 = sample();
        t2.seq += 1;
        stream.extend_from_slice(&encode(&t2));
        stream.extend_from_slice(&bad);
        let mut t3 = sample();
        t3.seq += 2;
        stream.extend_from_slice(&encode(&t3));
        let mut d = StreamDecoder::new(Limits::default());
        let out: Vec<_> = stream.into_iter().filter_map(|b| d.push(b)).collect();
        let good: Vec<_> = out.iter().filter_map(|r| r.ok()).map(|t| t.seq).collect();
        assert_eq!(good, vec![t2.seq, t3.seq]);
        assert!(out
            .iter()
            .any(|r| matches!(r, Err(TelegramError::Crc { .. }))));
    }

    #[test]
    fn sequence_tracking_sees_loss_duplicates_reordering_and_wrap() {
        let mut s = SequenceTracker::default();
        assert_eq!(s.classify(u32::MAX - 1), Sequence::First);
        assert_eq!(s.classify(u32::MAX), Sequence::InOrder { lost: 0 });
        assert_eq!(s.classify(2), Sequence::InOrder { lost: 2 }); // wrapped, 0 and 1 lost
        assert_eq!(s.classify(2), Sequence::Duplicate);
        assert_eq!(s.classify(1), Sequence::Reordered);
        assert_eq!(s.classify(3), Sequence::InOrder { lost: 0 });
        assert_eq!(s.classify(2_000_000), Sequence::Restart);
        assert_eq!(s.classify(2_000_001), Sequence::InOrder { lost: 0 });
        // A PLC that restarts its count at 0: a restart, not 2 million late telegrams.
        assert_eq!(s.classify(0), Sequence::Restart);
        assert_eq!(s.classify(1), Sequence::InOrder { lost: 0 });
        s.reset();
        assert_eq!(s.classify(77), Sequence::First);
    }

    fn finite(max: f32) -> impl Strategy<Value = f32> {
        -max..=max
    }

    proptest! {
        #[test]
        fn telegrams_roundtrip_bit_exact(seq in any::<u32>(), ms in any::<u32>(), m in 0u16..5, st in any::<u16>(),
            steer in proptest::array::uniform4(finite(180.0)), speed in proptest::array::uniform4(finite(5.0))) {
            let t = Telegram { seq, plc_time_ms: ms, mode: m, status: st, steer_deg: steer, speed_mps: speed };
            let d = decode(&encode(&t), &Limits::default()).unwrap();
            prop_assert_eq!(d.steer_deg.map(f32::to_bits), t.steer_deg.map(f32::to_bits));
            prop_assert_eq!(d, t);
        }

        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
            let _ = decode(&bytes, &Limits::default());
            let mut d = StreamDecoder::new(Limits::default());
            for b in bytes { let _ = d.push(b); }
        }
    }
}

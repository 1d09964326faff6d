//! Xsens XBus framing and MTData2 (docs/protocols.md §2).
//!
//! Frame: `FA FF MID LEN [EXTLEN(2)] DATA CS`; `LEN = 0xFF` announces a big-endian u16 length
//! (255–2048). Checksum: the sum of every byte after the preamble, CS included, is 0 mod 256.

/// Preamble.
pub const PREAMBLE: u8 = 0xFA;
/// Bus identifier of the master (the only one on a point-to-point link).
pub const BID: u8 = 0xFF;
/// Largest payload.
pub const MAX_DATA: usize = 2048;
/// Largest frame: preamble, BID, MID, LEN, EXTLEN, data, checksum.
pub const MAX_FRAME: usize = 6 + MAX_DATA + 1;

/// Message identifiers.
pub mod mid {
    /// Request the device id.
    pub const REQ_DID: u8 = 0x00;
    /// The device id (u32).
    pub const DEVICE_ID: u8 = 0x01;
    /// Go to measurement.
    pub const GO_TO_MEASUREMENT: u8 = 0x10;
    /// Acknowledge of GoToMeasurement.
    pub const GO_TO_MEASUREMENT_ACK: u8 = 0x11;
    /// Go to configuration.
    pub const GO_TO_CONFIG: u8 = 0x30;
    /// Acknowledge of GoToConfig.
    pub const GO_TO_CONFIG_ACK: u8 = 0x31;
    /// Measurement data.
    pub const MT_DATA2: u8 = 0x36;
    /// The device announces itself after power-up.
    pub const WAKE_UP: u8 = 0x3E;
    /// Acknowledge of WakeUp.
    pub const WAKE_UP_ACK: u8 = 0x3F;
    /// Reset.
    pub const RESET: u8 = 0x40;
    /// Acknowledge of Reset.
    pub const RESET_ACK: u8 = 0x41;
    /// An error reply (one byte code).
    pub const ERROR: u8 = 0x42;
    /// Set the output configuration.
    pub const SET_OUTPUT_CONFIGURATION: u8 = 0xC0;
    /// Acknowledge of SetOutputConfiguration (echoes the configuration).
    pub const SET_OUTPUT_CONFIGURATION_ACK: u8 = 0xC1;
}

/// MTData2 data identifiers (the type bits; the low nibble carries format and frame).
pub mod data_id {
    /// u16 packet counter.
    pub const PACKET_COUNTER: u16 = 0x1020;
    /// u32 sample time, 10 kHz ticks.
    pub const SAMPLE_TIME_FINE: u16 = 0x1060;
    /// Quaternion q0 (real), q1, q2, q3.
    pub const QUATERNION: u16 = 0x2010;
    /// Roll, pitch, yaw, degrees.
    pub const EULER_ANGLES: u16 = 0x2030;
    /// Acceleration x, y, z, m/s².
    pub const ACCELERATION: u16 = 0x4020;
    /// Rate of turn x, y, z, rad/s.
    pub const RATE_OF_TURN: u16 = 0x8020;
    /// u32 status word.
    pub const STATUS_WORD: u16 = 0xE020;
    /// Rate value meaning "every packet" in an output configuration.
    pub const EVERY_PACKET: u16 = 0xFFFF;
}

/// Number format of a float-valued MTData2 item (DataID & 0x3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NumberFormat {
    /// IEEE 754 single.
    Float32,
    /// Fixed point 12.20 in an i32.
    Fp1220,
    /// Fixed point 16.32: a u32 fraction, then an i16 integer part.
    Fp1632,
    /// IEEE 754 double.
    Float64,
}

impl NumberFormat {
    /// The format encoded in a DataID.
    pub fn of(id: u16) -> Self {
        match id & 0x3 {
            0 => Self::Float32,
            1 => Self::Fp1220,
            2 => Self::Fp1632,
            _ => Self::Float64,
        }
    }
    /// The DataID bits of this format.
    pub fn bits(self) -> u16 {
        match self {
            Self::Float32 => 0,
            Self::Fp1220 => 1,
            Self::Fp1632 => 2,
            Self::Float64 => 3,
        }
    }
    /// Bytes per value.
    pub fn width(self) -> usize {
        match self {
            Self::Float32 | Self::Fp1220 => 4,
            Self::Fp1632 => 6,
            Self::Float64 => 8,
        }
    }
    /// Writes `v` in this format.
    pub fn put(self, v: f64, out: &mut [u8]) {
        match self {
            Self::Float32 => out[..4].copy_from_slice(&(v as f32).to_be_bytes()),
            Self::Fp1220 => {
                out[..4].copy_from_slice(&((v * 1_048_576.0).round() as i32).to_be_bytes())
            }
            Self::Fp1632 => {
                let fixed = (v * 4_294_967_296.0).round() as i64;
                out[..4].copy_from_slice(&(fixed as u32).to_be_bytes());
                out[4..6].copy_from_slice(&((fixed >> 32) as i16).to_be_bytes());
            }
            Self::Float64 => out[..8].copy_from_slice(&v.to_be_bytes()),
        }
    }
    /// Reads one value in this format from the front of `b` (at least [`Self::width`] bytes).
    pub fn get(self, b: &[u8]) -> f64 {
        match self {
            Self::Float32 => f64::from(f32::from_be_bytes([b[0], b[1], b[2], b[3]])),
            Self::Fp1220 => f64::from(i32::from_be_bytes([b[0], b[1], b[2], b[3]])) / 1_048_576.0,
            Self::Fp1632 => {
                let frac = u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
                let int = i16::from_be_bytes([b[4], b[5]]);
                ((i64::from(int) << 32) | i64::from(frac)) as f64 / 4_294_967_296.0
            }
            Self::Float64 => f64::from_be_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

/// Coordinate frame of an orientation or vector item (DataID & 0xC).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CoordinateFrame {
    /// East-North-Up (yaw counter-clockwise).
    #[default]
    Enu,
    /// North-East-Down (yaw clockwise).
    Ned,
    /// North-West-Up.
    Nwu,
}

impl CoordinateFrame {
    fn of(id: u16) -> Option<Self> {
        match id & 0xC {
            0x0 => Some(Self::Enu),
            0x4 => Some(Self::Ned),
            0x8 => Some(Self::Nwu),
            _ => None,
        }
    }
}

/// Errors of XBus decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum XbusError {
    /// A frame's payload is longer than 2048 bytes.
    #[error("payload of {0} bytes exceeds the XBus maximum of 2048")]
    TooLong(usize),
    /// The output buffer is too small.
    #[error("output buffer of {have} bytes, {need} needed")]
    BufferTooSmall {
        /// Bytes needed.
        need: usize,
        /// Bytes available.
        have: usize,
    },
    /// An MTData2 item runs past the end of the message.
    #[error("MTData2 item {data_id:#06x} at byte {at} runs past the end of the message")]
    Truncated {
        /// The item.
        data_id: u16,
        /// Its offset.
        at: usize,
    },
    /// An MTData2 item has the wrong size for its type and format.
    #[error("MTData2 item {data_id:#06x} has {size} bytes, {expected} expected")]
    ItemSize {
        /// The item.
        data_id: u16,
        /// Its size field.
        size: u8,
        /// The size its type and format give.
        expected: usize,
    },
    /// An MTData2 item declares a coordinate frame that does not exist.
    #[error("MTData2 item {data_id:#06x} has the reserved coordinate frame bits 0xC")]
    Frame {
        /// The item.
        data_id: u16,
    },
    /// A float value is NaN or infinite.
    #[error("MTData2 item {data_id:#06x} holds a NaN or infinite value")]
    NotFinite {
        /// The item.
        data_id: u16,
    },
    /// More than 32 entries in an output configuration.
    #[error("an output configuration holds at most 32 entries, not {0}")]
    TooManyOutputs(usize),
}

/// The XBus checksum byte for a frame whose bytes after the preamble (CS excluded) are `body`.
pub fn checksum(body: &[u8]) -> u8 {
    0u8.wrapping_sub(body.iter().fold(0u8, |a, &b| a.wrapping_add(b)))
}

/// Encodes a frame into `out`; returns its length.
pub fn encode(mid: u8, data: &[u8], out: &mut [u8]) -> Result<usize, XbusError> {
    if data.len() > MAX_DATA {
        return Err(XbusError::TooLong(data.len()));
    }
    let header = if data.len() < 0xFF { 4 } else { 6 };
    let total = header + data.len() + 1;
    if out.len() < total {
        return Err(XbusError::BufferTooSmall {
            need: total,
            have: out.len(),
        });
    }
    out[0] = PREAMBLE;
    out[1] = BID;
    out[2] = mid;
    if header == 4 {
        out[3] = data.len() as u8;
    } else {
        out[3] = 0xFF;
        out[4..6].copy_from_slice(&(data.len() as u16).to_be_bytes());
    }
    out[header..header + data.len()].copy_from_slice(data);
    out[total - 1] = checksum(&out[1..total - 1]);
    Ok(total)
}

/// Writes a SetOutputConfiguration payload: `(DataID, rate)` pairs (rate in Hz, or
/// [`data_id::EVERY_PACKET`]).
pub fn output_configuration(items: &[(u16, u16)], out: &mut [u8]) -> Result<usize, XbusError> {
    if items.len() > 32 {
        return Err(XbusError::TooManyOutputs(items.len()));
    }
    let need = 4 * items.len();
    if out.len() < need {
        return Err(XbusError::BufferTooSmall {
            need,
            have: out.len(),
        });
    }
    for (i, (id, rate)) in items.iter().enumerate() {
        out[4 * i..4 * i + 2].copy_from_slice(&id.to_be_bytes());
        out[4 * i + 2..4 * i + 4].copy_from_slice(&rate.to_be_bytes());
    }
    Ok(need)
}

/// A decoded frame, borrowing the decoder's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    /// Message identifier.
    pub mid: u8,
    /// Payload.
    pub data: &'a [u8],
}

/// Counters of a [`FrameDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Frames decoded.
    pub frames: u64,
    /// Candidate frames whose checksum failed (the decoder resynchronised after each).
    pub checksum_errors: u64,
    /// Candidates with an impossible length.
    pub length_errors: u64,
    /// Bytes skipped to find a preamble.
    pub skipped_bytes: u64,
}

/// Streaming frame decoder. Feed bytes with [`Self::push`], then take every frame that is
/// complete with [`Self::next_frame`].
///
/// A false preamble inside data, or garbage that looks like a header, is found out by its
/// checksum; the decoder then searches again from the byte after that preamble, so no real
/// frame hidden behind a false start is lost.
#[derive(Clone)]
pub struct FrameDecoder {
    buf: [u8; 2 * MAX_FRAME],
    start: usize,
    end: usize,
    consumed: usize,
    stats: FrameStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self {
            buf: [0; 2 * MAX_FRAME],
            start: 0,
            end: 0,
            consumed: 0,
            stats: FrameStats::default(),
        }
    }
}

impl std::fmt::Debug for FrameDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameDecoder")
            .field("held", &(self.end - self.start))
            .field("stats", &self.stats)
            .finish()
    }
}

impl FrameDecoder {
    /// The decoder's counters.
    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    /// Appends one byte.
    pub fn push(&mut self, byte: u8) {
        self.release();
        if self.end == self.buf.len() {
            if self.start == 0 {
                // A caller that never takes frames: lose the oldest byte rather than panic.
                self.start = 1;
                self.stats.skipped_bytes += 1;
            }
            // Compact: everything before `start` has been dealt with.
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        self.buf[self.end] = byte;
        self.end += 1;
    }

    fn release(&mut self) {
        self.start += self.consumed;
        self.consumed = 0;
    }

    /// The next complete frame, if any. The frame borrows the decoder until the next call.
    pub fn next_frame(&mut self) -> Option<Frame<'_>> {
        self.release();
        loop {
            let b = &self.buf[self.start..self.end];
            if b.is_empty() {
                return None;
            }
            if b[0] != PREAMBLE {
                self.stats.skipped_bytes += 1;
                self.start += 1;
                continue;
            }
            if b.len() < 4 {
                return None;
            }
            if b[1] != BID {
                self.stats.skipped_bytes += 1;
                self.start += 1;
                continue;
            }
            let (header, len) = if b[3] == 0xFF {
                if b.len() < 6 {
                    return None;
                }
                (6, usize::from(u16::from_be_bytes([b[4], b[5]])))
            } else {
                (4, usize::from(b[3]))
            };
            if len > MAX_DATA || (header == 6 && len < 0xFF) {
                self.stats.length_errors += 1;
                self.start += 1;
                continue;
            }
            let total = header + len + 1;
            if b.len() < total {
                return None;
            }
            if b[1..total].iter().fold(0u8, |a, &x| a.wrapping_add(x)) != 0 {
                self.stats.checksum_errors += 1;
                self.start += 1;
                continue;
            }
            self.stats.frames += 1;
            self.consumed = total;
            let s = self.start;
            return Some(Frame {
                mid: self.buf[s + 2],
                data: &self.buf[s + header..s + header + len],
            });
        }
    }
}

/// The items of one MTData2 message that agvloc reads; others are skipped by their size.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MtData2 {
    /// Packet counter.
    pub packet_counter: Option<u16>,
    /// Sample time, 10 kHz ticks.
    pub sample_time_fine: Option<u32>,
    /// Roll, pitch, yaw, degrees, and their frame.
    pub euler_deg: Option<([f64; 3], CoordinateFrame)>,
    /// Orientation quaternion (q0 real) and its frame.
    pub quaternion: Option<([f64; 4], CoordinateFrame)>,
    /// Rate of turn x, y, z, rad/s, and its frame.
    pub rate_of_turn_radps: Option<([f64; 3], CoordinateFrame)>,
    /// Acceleration x, y, z, m/s², and its frame.
    pub acceleration_mps2: Option<([f64; 3], CoordinateFrame)>,
    /// Status word.
    pub status_word: Option<u32>,
    /// Items of other types, skipped.
    pub unknown_items: u16,
}

fn floats<const N: usize>(
    id: u16,
    payload: &[u8],
    size: u8,
) -> Result<([f64; N], CoordinateFrame), XbusError> {
    let fmt = NumberFormat::of(id);
    let expected = N * fmt.width();
    if payload.len() != expected {
        return Err(XbusError::ItemSize {
            data_id: id,
            size,
            expected,
        });
    }
    let frame = CoordinateFrame::of(id).ok_or(XbusError::Frame { data_id: id })?;
    let mut v = [0.0; N];
    for (i, x) in v.iter_mut().enumerate() {
        *x = fmt.get(&payload[i * fmt.width()..]);
        if !x.is_finite() {
            return Err(XbusError::NotFinite { data_id: id });
        }
    }
    Ok((v, frame))
}

fn fixed<const N: usize>(id: u16, payload: &[u8], size: u8) -> Result<[u8; N], XbusError> {
    payload.try_into().map_err(|_| XbusError::ItemSize {
        data_id: id,
        size,
        expected: N,
    })
}

/// Parses an MTData2 payload.
pub fn parse_mtdata2(data: &[u8]) -> Result<MtData2, XbusError> {
    let mut out = MtData2::default();
    let mut at = 0;
    while at < data.len() {
        if data.len() - at < 3 {
            let id = if data.len() - at == 2 {
                u16::from_be_bytes([data[at], data[at + 1]])
            } else {
                0
            };
            return Err(XbusError::Truncated { data_id: id, at });
        }
        let id = u16::from_be_bytes([data[at], data[at + 1]]);
        let size = data[at + 2];
        let body = at + 3;
        let Some(payload) = data.get(body..body + usize::from(size)) else {
            return Err(XbusError::Truncated { data_id: id, at });
        };
        match id & 0xFFF0 {
            data_id::PACKET_COUNTER => {
                out.packet_counter = Some(u16::from_be_bytes(fixed(id, payload, size)?))
            }
            data_id::SAMPLE_TIME_FINE => {
                out.sample_time_fine = Some(u32::from_be_bytes(fixed(id, payload, size)?))
            }
            data_id::STATUS_WORD => {
                out.status_word = Some(u32::from_be_bytes(fixed(id, payload, size)?))
            }
            data_id::EULER_ANGLES => out.euler_deg = Some(floats(id, payload, size)?),
            data_id::QUATERNION => out.quaternion = Some(floats(id, payload, size)?),
            data_id::RATE_OF_TURN => out.rate_of_turn_radps = Some(floats(id, payload, size)?),
            data_id::ACCELERATION => out.acceleration_mps2 = Some(floats(id, payload, size)?),
            _ => out.unknown_items = out.unknown_items.saturating_add(1),
        }
        at = body + usize::from(size);
    }
    Ok(out)
}

/// Builds an MTData2 payload item by item (the simulated IMU's side).
#[derive(Debug)]
pub struct MtData2Writer<'a> {
    out: &'a mut [u8],
    len: usize,
}

impl<'a> MtData2Writer<'a> {
    /// Writes into `out`.
    pub fn new(out: &'a mut [u8]) -> Self {
        Self { out, len: 0 }
    }

    /// Bytes written.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing was written.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn item(&mut self, id: u16, size: usize) -> Result<&mut [u8], XbusError> {
        let need = self.len + 3 + size;
        if need > self.out.len() || size > 255 {
            return Err(XbusError::BufferTooSmall {
                need,
                have: self.out.len(),
            });
        }
        self.out[self.len..self.len + 2].copy_from_slice(&id.to_be_bytes());
        self.out[self.len + 2] = size as u8;
        let body = self.len + 3;
        self.len = need;
        Ok(&mut self.out[body..need])
    }

    /// An item of raw bytes (any DataID).
    pub fn bytes(&mut self, id: u16, payload: &[u8]) -> Result<(), XbusError> {
        self.item(id, payload.len())?.copy_from_slice(payload);
        Ok(())
    }

    /// A float-vector item of type `id` (format and frame bits are taken from `id`).
    pub fn floats(&mut self, id: u16, values: &[f64]) -> Result<(), XbusError> {
        let fmt = NumberFormat::of(id);
        let w = fmt.width();
        let dst = self.item(id, values.len() * w)?;
        for (i, &v) in values.iter().enumerate() {
            fmt.put(v, &mut dst[i * w..]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn frames_of(stream: &[u8]) -> (Vec<(u8, Vec<u8>)>, FrameStats) {
        let mut d = FrameDecoder::default();
        let mut out = Vec::new();
        for &b in stream {
            d.push(b);
            while let Some(f) = d.next_frame() {
                out.push((f.mid, f.data.to_vec()));
            }
        }
        (out, d.stats())
    }

    /// The byte vectors of docs/protocols.md §2.
    #[test]
    fn golden_vectors_from_the_protocol_document() {
        let mut out = [0u8; 64];
        let n = encode(mid::GO_TO_CONFIG, &[], &mut out).unwrap();
        assert_eq!(&out[..n], &[0xFA, 0xFF, 0x30, 0x00, 0xD1]);
        let n = encode(mid::GO_TO_MEASUREMENT, &[], &mut out).unwrap();
        assert_eq!(&out[..n], &[0xFA, 0xFF, 0x10, 0x00, 0xF1]);
        let n = encode(mid::REQ_DID, &[], &mut out).unwrap();
        assert_eq!(&out[..n], &[0xFA, 0xFF, 0x00, 0x00, 0x01]);
        let mut cfg = [0u8; 16];
        let m = output_configuration(
            &[
                (data_id::PACKET_COUNTER, data_id::EVERY_PACKET),
                (data_id::SAMPLE_TIME_FINE, data_id::EVERY_PACKET),
                (data_id::EULER_ANGLES, 100),
                (data_id::RATE_OF_TURN, 100),
            ],
            &mut cfg,
        )
        .unwrap();
        let n = encode(mid::SET_OUTPUT_CONFIGURATION, &cfg[..m], &mut out).unwrap();
        assert_eq!(
            &out[..n],
            &[
                0xFA, 0xFF, 0xC0, 0x10, 0x10, 0x20, 0xFF, 0xFF, 0x10, 0x60, 0xFF, 0xFF, 0x20, 0x30,
                0x00, 0x64, 0x80, 0x20, 0x00, 0x64, 0xDD
            ]
        );
        assert_eq!(
            frames_of(&out[..n]).0,
            vec![(mid::SET_OUTPUT_CONFIGURATION, cfg[..m].to_vec())]
        );
    }

    #[test]
    fn fixed_point_formats_follow_the_definitions() {
        let mut b = [0u8; 8];
        NumberFormat::Fp1220.put(1.5, &mut b);
        assert_eq!(&b[..4], &(1_572_864i32).to_be_bytes()); // round(1.5·2²⁰)
        NumberFormat::Fp1632.put(-1.25, &mut b);
        // −1.25·2³² = −5368709120 = 0xFFFF_FFFE_C000_0000: fraction C0000000, integer −2.
        assert_eq!(&b[..6], &[0xC0, 0x00, 0x00, 0x00, 0xFF, 0xFE]);
        assert_eq!(NumberFormat::Fp1632.get(&b), -1.25);
        assert_eq!(NumberFormat::of(0x2033), NumberFormat::Float64);
    }

    #[test]
    fn extended_length_frames_decode() {
        let data: Vec<u8> = (0..600u32).map(|i| (i * 31 % 256) as u8).collect();
        let mut out = vec![0u8; MAX_FRAME];
        let n = encode(mid::MT_DATA2, &data, &mut out).unwrap();
        assert_eq!(&out[3..6], &[0xFF, 0x02, 0x58]);
        assert_eq!(frames_of(&out[..n]).0, vec![(mid::MT_DATA2, data)]);
        assert!(matches!(
            encode(0x36, &[0; 2049], &mut out),
            Err(XbusError::TooLong(2049))
        ));
    }

    #[test]
    fn a_false_preamble_claiming_a_long_frame_hides_nothing() {
        let mut stream = vec![0x00, 0xFA, 0x12];
        // A false start that claims 2000 bytes; the real frames follow inside its "payload".
        stream.extend_from_slice(&[0xFA, 0xFF, 0x36, 0xFF, 0x07, 0xD0]);
        let mut real = Vec::new();
        let mut out = [0u8; 64];
        for k in 0..50u8 {
            let n = encode(mid::MT_DATA2, &[0x10, 0x20, 0x02, 0, k], &mut out).unwrap();
            real.extend_from_slice(&out[..n]);
        }
        stream.extend_from_slice(&real);
        stream.extend(std::iter::repeat_n(0x55, 2100)); // let the false frame complete and fail
        let (frames, stats) = frames_of(&stream);
        assert_eq!(frames.len(), 50);
        assert_eq!(frames[49].1[4], 49);
        assert!(stats.checksum_errors >= 1);
    }

    #[test]
    fn mtdata2_in_every_number_format() {
        for fmt in [
            NumberFormat::Float32,
            NumberFormat::Fp1220,
            NumberFormat::Fp1632,
            NumberFormat::Float64,
        ] {
            let mut buf = [0u8; 256];
            let mut w = MtData2Writer::new(&mut buf);
            w.bytes(data_id::PACKET_COUNTER, &7u16.to_be_bytes())
                .unwrap();
            w.bytes(data_id::SAMPLE_TIME_FINE, &123_456u32.to_be_bytes())
                .unwrap();
            w.floats(data_id::EULER_ANGLES | fmt.bits(), &[1.5, -2.25, 179.5])
                .unwrap();
            w.floats(
                data_id::RATE_OF_TURN | fmt.bits() | 0x4,
                &[0.0, 0.125, -0.5],
            )
            .unwrap();
            w.bytes(0x7030, &[1, 2, 3]).unwrap(); // an item agvloc does not read
            w.bytes(data_id::STATUS_WORD, &3u32.to_be_bytes()).unwrap();
            let n = w.len();
            let m = parse_mtdata2(&buf[..n]).unwrap();
            assert_eq!(m.packet_counter, Some(7));
            assert_eq!(m.sample_time_fine, Some(123_456));
            assert_eq!(
                m.euler_deg,
                Some(([1.5, -2.25, 179.5], CoordinateFrame::Enu)),
                "{fmt:?}"
            );
            assert_eq!(
                m.rate_of_turn_radps,
                Some(([0.0, 0.125, -0.5], CoordinateFrame::Ned))
            );
            assert_eq!(m.status_word, Some(3));
            assert_eq!(m.unknown_items, 1);
        }
    }

    #[test]
    fn malformed_mtdata2_is_an_error_naming_the_item() {
        assert!(matches!(
            parse_mtdata2(&[0x20, 0x30, 0x0C, 0, 0]),
            Err(XbusError::Truncated {
                data_id: 0x2030,
                at: 0
            })
        ));
        assert!(matches!(
            parse_mtdata2(&[0x10, 0x20, 0x03, 0, 0, 0]),
            Err(XbusError::ItemSize {
                data_id: 0x1020,
                expected: 2,
                ..
            })
        ));
        let mut nan = [0x80, 0x20, 0x0C, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        nan[3..7].copy_from_slice(&f32::NAN.to_be_bytes());
        assert!(matches!(
            parse_mtdata2(&nan),
            Err(XbusError::NotFinite { data_id: 0x8020 })
        ));
        assert!(matches!(
            parse_mtdata2(&[0x80]),
            Err(XbusError::Truncated { .. })
        ));
    }

    #[test]
    fn pushing_without_taking_frames_never_panics() {
        let mut d = FrameDecoder::default();
        for i in 0..3 * MAX_FRAME {
            d.push((i % 251) as u8);
        }
        let mut out = [0u8; 8];
        let n = encode(mid::WAKE_UP, &[], &mut out).unwrap();
        for &b in &out[..n] {
            d.push(b);
        }
        let mut last = None;
        while let Some(f) = d.next_frame() {
            last = Some(f.mid);
        }
        assert_eq!(last, Some(mid::WAKE_UP));
    }

    proptest! {
        #[test]
        fn frames_roundtrip_through_garbage(mid_ in any::<u8>(), data in proptest::collection::vec(any::<u8>(), 0..700),
                                             junk in proptest::collection::vec(any::<u8>(), 0..40)) {
            let mut out = vec![0u8; MAX_FRAME];
            let n = encode(mid_, &data, &mut out).unwrap();
            let mut stream: Vec<u8> = junk.into_iter().filter(|&b| b != PREAMBLE).collect();
            stream.extend_from_slice(&out[..n]);
            let (frames, _) = frames_of(&stream);
            prop_assert_eq!(frames, vec![(mid_, data)]);
        }

        #[test]
        fn fp1632_and_fp1220_roundtrip_within_their_resolution(v in -32000.0f64..32000.0, w in -2000.0f64..2000.0) {
            let mut b = [0u8; 8];
            NumberFormat::Fp1632.put(v, &mut b);
            prop_assert!((NumberFormat::Fp1632.get(&b) - v).abs() <= 0.5 / 4_294_967_296.0 + 1e-12 * v.abs());
            NumberFormat::Fp1220.put(w, &mut b);
            prop_assert!((NumberFormat::Fp1220.get(&b) - w).abs() <= 0.5 / 1_048_576.0 + 1e-12);
        }

        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..3000)) {
            let _ = frames_of(&bytes);
            let _ = parse_mtdata2(&bytes);
        }
    }
}

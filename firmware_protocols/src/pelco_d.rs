//! Pelco-D with the extended absolute-position commands (docs/protocols.md §1).
//!
//! Frame: `FF addr cmd1 cmd2 data1 data2 cks`, `cks = (addr + cmd1 + cmd2 + data1 + data2) & 0xFF`.
//! Replies: a 4-byte general acknowledge `FF addr alarm cks` (cks = the command's checksum +
//! alarm) and 7-byte extended position replies `FF addr 00 59|5B MSB LSB cks`.

/// Frame synchronisation byte.
pub const SYNC: u8 = 0xFF;

/// Largest pan or tilt position: 359.99°, in hundredths of a degree.
pub const MAX_POSITION: u16 = 35_999;

/// A command to the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Stop all motion.
    Stop,
    /// Pan right at `speed` (0x00–0x3F).
    PanRight {
        /// Speed, 0x00–0x3F.
        speed: u8,
    },
    /// Pan left at `speed` (0x00–0x3F).
    PanLeft {
        /// Speed, 0x00–0x3F.
        speed: u8,
    },
    /// Make the current position 0°.
    SetZero,
    /// Go to an absolute pan position.
    SetPan {
        /// Hundredths of a degree, 0–35999.
        hundredths: u16,
    },
    /// Ask for the pan position (reply 0x59).
    QueryPan,
    /// Ask for the tilt position (reply 0x5B).
    QueryTilt,
    /// Restart the head.
    RemoteReset,
}

/// A command could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    /// Speed beyond 0x3F.
    #[error("pan speed {0:#04x} is beyond the maximum 0x3f")]
    Speed(u8),
    /// Position beyond 359.99°.
    #[error("pan position {0} (hundredths of a degree) is beyond 35999")]
    Position(u16),
}

impl Command {
    /// The four bytes cmd1 cmd2 data1 data2.
    fn body(self) -> Result<[u8; 4], CommandError> {
        Ok(match self {
            Command::Stop => [0x00, 0x00, 0x00, 0x00],
            Command::PanRight { speed } | Command::PanLeft { speed } if speed > 0x3F => {
                return Err(CommandError::Speed(speed))
            }
            Command::PanRight { speed } => [0x00, 0x02, speed, 0x00],
            Command::PanLeft { speed } => [0x00, 0x04, speed, 0x00],
            Command::SetZero => [0x00, 0x49, 0x00, 0x00],
            Command::SetPan { hundredths } if hundredths > MAX_POSITION => {
                return Err(CommandError::Position(hundredths))
            }
            Command::SetPan { hundredths } => {
                let [hi, lo] = hundredths.to_be_bytes();
                [0x00, 0x4B, hi, lo]
            }
            Command::QueryPan => [0x00, 0x51, 0x00, 0x00],
            Command::QueryTilt => [0x00, 0x53, 0x00, 0x00],
            Command::RemoteReset => [0x00, 0x0F, 0x00, 0x00],
        })
    }

    /// The reply the head gives: a position reply for queries, else a general acknowledge.
    pub fn expected_reply(self) -> Expect {
        match self {
            Command::QueryPan => Expect::Position(Axis::Pan),
            Command::QueryTilt => Expect::Position(Axis::Tilt),
            _ => Expect::Ack,
        }
    }
}

/// The Pelco-D checksum: the sum of `bytes` modulo 256.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |a, &b| a.wrapping_add(b))
}

/// Encodes `command` for the head at `address`.
pub fn encode(address: u8, command: Command) -> Result<[u8; 7], CommandError> {
    let [c1, c2, d1, d2] = command.body()?;
    let cks = checksum(&[address, c1, c2, d1, d2]);
    Ok([SYNC, address, c1, c2, d1, d2, cks])
}

/// Decodes a 7-byte command frame (what a head receives): for the simulated head and for
/// reading recorded traffic.
pub fn decode_command(frame: &[u8; 7]) -> Result<(u8, Command), FrameError> {
    if frame[0] != SYNC {
        return Err(FrameError::Sync);
    }
    if checksum(&frame[1..6]) != frame[6] {
        return Err(FrameError::Checksum);
    }
    let [_, addr, c1, c2, d1, d2, _] = *frame;
    let cmd = match (c1, c2, d1, d2) {
        (0, 0x00, 0, 0) => Command::Stop,
        (0, 0x02, s, 0) if s <= 0x3F => Command::PanRight { speed: s },
        (0, 0x04, s, 0) if s <= 0x3F => Command::PanLeft { speed: s },
        (0, 0x49, 0, 0) => Command::SetZero,
        (0, 0x4B, hi, lo) if u16::from_be_bytes([hi, lo]) <= MAX_POSITION => Command::SetPan {
            hundredths: u16::from_be_bytes([hi, lo]),
        },
        (0, 0x51, 0, 0) => Command::QueryPan,
        (0, 0x53, 0, 0) => Command::QueryTilt,
        (0, 0x0F, 0, 0) => Command::RemoteReset,
        _ => return Err(FrameError::Unsupported),
    };
    Ok((addr, cmd))
}

/// Pan or tilt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    /// Pan (reply 0x59).
    Pan,
    /// Tilt (reply 0x5B).
    Tilt,
}

/// A reply from the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    /// General acknowledge with the head's alarm byte.
    Ack {
        /// Head address.
        address: u8,
        /// Alarm bits (0 = none).
        alarm: u8,
    },
    /// An extended position reply.
    Position {
        /// Head address.
        address: u8,
        /// Which axis.
        axis: Axis,
        /// Hundredths of a degree.
        hundredths: u16,
    },
}

impl Reply {
    /// Encodes a reply (the simulated head's side). An acknowledge's checksum depends on the
    /// command it acknowledges: pass that command's checksum.
    pub fn encode(self, command_checksum: u8, out: &mut [u8; 7]) -> usize {
        match self {
            Reply::Ack { address, alarm } => {
                out[..4].copy_from_slice(&[
                    SYNC,
                    address,
                    alarm,
                    command_checksum.wrapping_add(alarm),
                ]);
                4
            }
            Reply::Position {
                address,
                axis,
                hundredths,
            } => {
                let c2 = match axis {
                    Axis::Pan => 0x59,
                    Axis::Tilt => 0x5B,
                };
                let [hi, lo] = hundredths.to_be_bytes();
                let cks = checksum(&[address, 0x00, c2, hi, lo]);
                *out = [SYNC, address, 0x00, c2, hi, lo, cks];
                7
            }
        }
    }
}

/// What the decoder is waiting for, set by the driver when it sends a command: an
/// acknowledge's checksum depends on the command, and a 4-byte acknowledge can look like the
/// start of a 7-byte reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    /// A general acknowledge.
    Ack,
    /// A position reply.
    Position(Axis),
}

/// A frame was not valid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The first byte is not 0xFF.
    #[error("missing 0xFF sync byte")]
    Sync,
    /// The checksum does not match.
    #[error("checksum mismatch")]
    Checksum,
    /// A well-formed frame of a function agvloc does not use.
    #[error("unsupported Pelco-D function")]
    Unsupported,
}

/// Counters of a [`ReplyDecoder`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReplyStats {
    /// Replies decoded.
    pub replies: u64,
    /// Bytes skipped to find a frame (garbage, replies to nobody).
    pub skipped_bytes: u64,
    /// Candidate frames with a wrong checksum.
    pub checksum_errors: u64,
}

/// Streaming decoder of the head's replies. Tell it what to expect ([`Self::expect`]) when a
/// command goes out; feed it bytes as they arrive.
#[derive(Debug, Clone)]
pub struct ReplyDecoder {
    address: u8,
    expect: Option<(Expect, u8)>,
    buf: [u8; 7],
    len: usize,
    stats: ReplyStats,
}

impl ReplyDecoder {
    /// A decoder for the head at `address`.
    pub fn new(address: u8) -> Self {
        Self {
            address,
            expect: None,
            buf: [0; 7],
            len: 0,
            stats: ReplyStats::default(),
        }
    }

    /// The decoder's counters.
    pub fn stats(&self) -> ReplyStats {
        self.stats
    }

    /// A command with checksum `command_checksum` went out and `expect` is its reply.
    pub fn expect(&mut self, expect: Expect, command_checksum: u8) {
        self.expect = Some((expect, command_checksum));
    }

    /// Forgets the expectation (its reply timed out).
    pub fn expect_nothing(&mut self) {
        self.expect = None;
    }

    /// Feeds one byte; returns a reply when one is complete.
    pub fn push(&mut self, byte: u8) -> Option<Reply> {
        if self.len == self.buf.len() {
            self.drop_front(1);
        }
        self.buf[self.len] = byte;
        self.len += 1;
        loop {
            match self.try_frame() {
                Scan::Need => return None,
                Scan::Skip(n) => self.drop_front(n),
                Scan::Reply(r, n) => {
                    self.drop_front(n);
                    self.stats.replies += 1;
                    self.expect = None;
                    return Some(r);
                }
            }
            if self.len == 0 {
                return None;
            }
        }
    }

    fn drop_front(&mut self, n: usize) {
        let n = n.min(self.len);
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    fn try_frame(&mut self) -> Scan {
        let b = &self.buf[..self.len];
        if b[0] != SYNC {
            self.stats.skipped_bytes += 1;
            return Scan::Skip(1);
        }
        if b.len() < 2 {
            return Scan::Need;
        }
        if b[1] != self.address {
            self.stats.skipped_bytes += 1;
            return Scan::Skip(1);
        }
        match self.expect {
            Some((Expect::Ack, cks)) => {
                if b.len() < 4 {
                    return Scan::Need;
                }
                if b[3] == cks.wrapping_add(b[2]) {
                    Scan::Reply(
                        Reply::Ack {
                            address: b[1],
                            alarm: b[2],
                        },
                        4,
                    )
                } else {
                    self.stats.checksum_errors += 1;
                    Scan::Skip(1)
                }
            }
            Some((Expect::Position(_), _)) | None => {
                // Unsolicited bytes are only decodable as position replies.
                if b.len() < 4 {
                    return Scan::Need;
                }
                let axis = match (b[2], b[3]) {
                    (0x00, 0x59) => Axis::Pan,
                    (0x00, 0x5B) => Axis::Tilt,
                    _ => {
                        self.stats.skipped_bytes += 1;
                        return Scan::Skip(1);
                    }
                };
                if b.len() < 7 {
                    return Scan::Need;
                }
                if checksum(&b[1..6]) != b[6] {
                    self.stats.checksum_errors += 1;
                    return Scan::Skip(1);
                }
                let hundredths = u16::from_be_bytes([b[4], b[5]]);
                Scan::Reply(
                    Reply::Position {
                        address: b[1],
                        axis,
                        hundredths,
                    },
                    7,
                )
            }
        }
    }
}

enum Scan {
    Need,
    Skip(usize),
    Reply(Reply, usize),
}

/// Streaming decoder of command frames (the simulated head's side).
#[derive(Debug, Clone, Default)]
pub struct CommandDecoder {
    buf: [u8; 7],
    len: usize,
    /// Bytes skipped to find a frame.
    pub skipped_bytes: u64,
    /// Frames with a wrong checksum or an unsupported function.
    pub bad_frames: u64,
}

impl CommandDecoder {
    /// Feeds one byte; returns `(address, command, checksum)` when a command is complete.
    pub fn push(&mut self, byte: u8) -> Option<(u8, Command, u8)> {
        if self.len == 0 && byte != SYNC {
            self.skipped_bytes += 1;
            return None;
        }
        self.buf[self.len] = byte;
        self.len += 1;
        if self.len < 7 {
            return None;
        }
        let frame = self.buf;
        match decode_command(&frame) {
            Ok((addr, cmd)) => {
                self.len = 0;
                Some((addr, cmd, frame[6]))
            }
            Err(_) => {
                self.bad_frames += 1;
                // Resynchronise on the next 0xFF inside the bad frame.
                let next = frame[1..].iter().position(|&b| b == SYNC).map(|p| p + 1);
                match next {
                    Some(p) => {
                        self.buf.copy_within(p..7, 0);
                        self.len = 7 - p;
                    }
                    None => self.len = 0,
                }
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The byte vectors of docs/protocols.md §1.
    #[test]
    fn golden_vectors_from_the_protocol_document() {
        assert_eq!(
            encode(1, Command::SetPan { hundredths: 9000 }).unwrap(),
            [0xFF, 0x01, 0x00, 0x4B, 0x23, 0x28, 0x97]
        );
        assert_eq!(
            encode(1, Command::QueryPan).unwrap(),
            [0xFF, 0x01, 0x00, 0x51, 0x00, 0x00, 0x52]
        );
        let mut d = ReplyDecoder::new(1);
        d.expect(Expect::Position(Axis::Pan), 0x52);
        let mut got = None;
        for b in [0xFF, 0x01, 0x00, 0x59, 0x00, 0x00, 0x5A] {
            got = d.push(b).or(got);
        }
        assert_eq!(
            got,
            Some(Reply::Position {
                address: 1,
                axis: Axis::Pan,
                hundredths: 0
            })
        );
    }

    #[test]
    fn out_of_range_commands_are_refused() {
        assert_eq!(
            encode(1, Command::SetPan { hundredths: 36_000 }),
            Err(CommandError::Position(36_000))
        );
        assert_eq!(
            encode(1, Command::PanLeft { speed: 0x40 }),
            Err(CommandError::Speed(0x40))
        );
    }

    #[test]
    fn ack_is_told_apart_from_a_position_reply_by_the_expectation() {
        // A command whose checksum is 0x59 is acknowledged with FF 01 00 59: the same four
        // bytes that start a pan reply.
        let mut d = ReplyDecoder::new(1);
        d.expect(Expect::Ack, 0x59);
        let got: Vec<_> = [0xFF, 0x01, 0x00, 0x59]
            .into_iter()
            .filter_map(|b| d.push(b))
            .collect();
        assert_eq!(
            got,
            vec![Reply::Ack {
                address: 1,
                alarm: 0
            }]
        );
    }

    #[test]
    fn garbage_and_other_addresses_are_skipped_and_counted() {
        let mut d = ReplyDecoder::new(1);
        let mut out = [0u8; 7];
        let n = Reply::Position {
            address: 1,
            axis: Axis::Pan,
            hundredths: 12_345,
        }
        .encode(0, &mut out);
        let mut stream = vec![0x00, 0xFF, 0xFF, 0x02, 0x00, 0x59, 0x01, 0x02, 0x5E];
        stream.extend_from_slice(&[0xFF, 0x01, 0x00, 0x59, 0x30, 0x39, 0x00]); // bad checksum
        stream.extend_from_slice(&out[..n]);
        let got: Vec<_> = stream.into_iter().filter_map(|b| d.push(b)).collect();
        assert_eq!(
            got,
            vec![Reply::Position {
                address: 1,
                axis: Axis::Pan,
                hundredths: 12_345
            }]
        );
        assert_eq!(d.stats().checksum_errors, 1);
        assert!(d.stats().skipped_bytes > 0);
    }

    fn command() -> impl Strategy<Value = Command> {
        prop_oneof![
            Just(Command::Stop),
            (0u8..=0x3F).prop_map(|speed| Command::PanRight { speed }),
            (0u8..=0x3F).prop_map(|speed| Command::PanLeft { speed }),
            Just(Command::SetZero),
            (0u16..=MAX_POSITION).prop_map(|hundredths| Command::SetPan { hundredths }),
            Just(Command::QueryPan),
            Just(Command::QueryTilt),
            Just(Command::RemoteReset),
        ]
    }

    proptest! {
        #[test]
        fn commands_roundtrip_through_garbage(addr in any::<u8>(), cmd in command(), junk in proptest::collection::vec(any::<u8>(), 0..20)) {
            let frame = encode(addr, cmd).unwrap();
            let mut d = CommandDecoder::default();
            let mut got = None;
            for b in junk.iter().copied().filter(|&b| b != SYNC).chain(frame) {
                got = d.push(b).or(got);
            }
            prop_assert_eq!(got, Some((addr, cmd, frame[6])));
        }

        #[test]
        fn position_replies_roundtrip(addr in any::<u8>(), h in any::<u16>(), tilt in any::<bool>()) {
            let axis = if tilt { Axis::Tilt } else { Axis::Pan };
            let r = Reply::Position { address: addr, axis, hundredths: h };
            let mut out = [0; 7];
            let n = r.encode(0, &mut out);
            let mut d = ReplyDecoder::new(addr);
            let got: Vec<_> = out[..n].iter().filter_map(|&b| d.push(b)).collect();
            prop_assert_eq!(got, vec![r]);
        }

        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200), ack in any::<bool>(), cks in any::<u8>()) {
            let mut d = ReplyDecoder::new(1);
            if ack { d.expect(Expect::Ack, cks) }
            let mut c = CommandDecoder::default();
            for b in bytes { let _ = d.push(b); let _ = c.push(b); }
        }
    }
}

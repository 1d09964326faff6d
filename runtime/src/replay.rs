//! Replay of recorded raw device traffic (`raw/*` channels of an `agvloc record` file) into the
//! real drivers: a serial [`ReplayLink`], and the received chunks of `raw/plc` for the PLC
//! receiver. Only what the device sent is replayed; what the driver writes goes nowhere.

use agvloc_bus::clock::Clock;
use agvloc_bus::payload::{RawHeader, DIRECTION_RX};
use agvloc_bus::topic::{RawPlcTopic, SliceTopic};
use agvloc_bus::wire::{Wire, WireField};
use agvloc_plc::receiver::{Chunk, Framing, Receiver};
use agvloc_record::{Reader, RecordError};
use agvloc_serial::{Link, LinkError, LinkStats};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// `raw/plc` link tag: the chunk is one UDP datagram.
pub const PLC_LINK_UDP: u32 = 0;
/// `raw/plc` link tag: the chunk is bytes of a TCP stream.
pub const PLC_LINK_TCP: u32 = 1;

/// A received chunk of recorded raw traffic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawChunk {
    /// When it was received, host ns.
    pub t_ns: u64,
    /// The link tag of its header.
    pub link: u32,
    /// The bytes.
    pub bytes: Vec<u8>,
}

/// The received chunks of one `raw/*` topic of a recording, in order.
pub struct RawReplay {
    reader: Reader,
    topic: String,
    path: PathBuf,
}

impl RawReplay {
    /// Opens `path` for the chunks of `topic` (`raw/imu`, `raw/platform`, `raw/plc`).
    pub fn open(path: impl AsRef<Path>, topic: &str) -> Result<Self, RecordError> {
        Ok(Self {
            reader: Reader::open(path.as_ref())?,
            topic: topic.to_owned(),
            path: path.as_ref().to_path_buf(),
        })
    }

    /// The next received chunk, or `None` at the end. Chunks the driver sent are skipped; a
    /// message whose header does not decode is an error naming the file.
    pub fn next_chunk(&mut self) -> Option<Result<RawChunk, RecordError>> {
        const HEADER: usize = <RawHeader as WireField>::WIRE_LEN;
        for m in self.reader.by_ref() {
            let m = match m {
                Ok(m) => m,
                Err(e) => return Some(Err(e)),
            };
            if m.channel.topic != self.topic {
                continue;
            }
            let header = match m.data.get(..HEADER).map(RawHeader::from_wire) {
                Some(Ok(h)) => h,
                _ => {
                    return Some(Err(RecordError::Mcap {
                        path: self.path.clone(),
                        what: "raw message",
                        reason: format!(
                            "message {} of {} has no valid raw header",
                            m.sequence, self.topic
                        ),
                    }))
                }
            };
            if header.direction != DIRECTION_RX {
                continue;
            }
            return Some(Ok(RawChunk {
                t_ns: header.msg.t_event_ns,
                link: header.link,
                bytes: m.data[HEADER..].to_vec(),
            }));
        }
        None
    }
}

/// A serial link that plays back what a device sent, chunk by chunk, as fast as it is read.
pub struct ReplayLink {
    replay: RawReplay,
    pending: Vec<u8>,
    stats: LinkStats,
    ended: bool,
    received_ns: Arc<AtomicU64>,
}

/// The reception time of the chunk a [`ReplayLink`] read last, as a clock: a driver given
/// it stamps replayed bytes with the times they were received when recorded, so that a
/// replay gives the recorded outputs bit for bit, at any speed.
#[derive(Debug, Clone)]
pub struct ReceptionClock(Arc<AtomicU64>);

impl ReceptionClock {
    /// A clock reading `cell`, which whoever receives the bytes sets (a live link's tap).
    pub fn shared(cell: Arc<AtomicU64>) -> Self {
        Self(cell)
    }
}

impl Clock for ReceptionClock {
    fn now_ns(&self) -> u64 {
        self.0.load(Ordering::Acquire)
    }
}

impl ReplayLink {
    /// Plays back `topic` of the recording at `path`.
    pub fn open(path: impl AsRef<Path>, topic: &str) -> Result<Self, RecordError> {
        Ok(Self {
            replay: RawReplay::open(path, topic)?,
            pending: Vec::new(),
            stats: LinkStats::default(),
            ended: false,
            received_ns: Arc::new(AtomicU64::new(0)),
        })
    }

    /// The clock of the recorded reception times (see [`ReceptionClock`]).
    pub fn reception_clock(&self) -> ReceptionClock {
        ReceptionClock(self.received_ns.clone())
    }
}

impl Link for ReplayLink {
    fn read(&mut self, buf: &mut [u8], _timeout: Duration) -> Result<usize, LinkError> {
        if self.pending.is_empty() {
            match self.replay.next_chunk() {
                Some(Ok(c)) => {
                    self.received_ns.store(c.t_ns, Ordering::Release);
                    self.pending = c.bytes;
                }
                Some(Err(e)) => {
                    return Err(LinkError::Disconnected {
                        path: self.replay.path.clone(),
                        reason: e.to_string(),
                    })
                }
                None => {
                    self.ended = true;
                    return Err(LinkError::Disconnected {
                        path: self.replay.path.clone(),
                        reason: "end of the recording".to_owned(),
                    });
                }
            }
        }
        let n = buf.len().min(self.pending.len());
        buf[..n].copy_from_slice(&self.pending[..n]);
        self.pending.drain(..n);
        self.stats.bytes_in += n as u64;
        Ok(n)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.stats.bytes_out += bytes.len() as u64;
        Ok(())
    }
    fn discard_input(&mut self) {}
    fn connected(&self) -> bool {
        !self.ended
    }
    fn stats(&self) -> LinkStats {
        self.stats
    }
    fn describe(&self) -> String {
        format!("{} ({})", self.replay.path.display(), self.replay.topic)
    }
}

/// The received chunks of a recording's `raw/plc` as a PLC [`Receiver`], framed as they were
/// recorded (datagrams, or a TCP stream), each with its recorded reception time.
pub struct PlcReplay {
    replay: RawReplay,
    framing: Framing,
    first: Option<RawChunk>,
    ended: bool,
}

impl PlcReplay {
    /// Opens the `raw/plc` channel of `path`.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let mut replay = RawReplay::open(path, <RawPlcTopic as SliceTopic>::NAME)?;
        let first = replay.next_chunk().transpose()?;
        let framing = match first.as_ref().map(|c| c.link) {
            Some(PLC_LINK_TCP) => Framing::Stream,
            _ => Framing::Datagram,
        };
        Ok(Self {
            ended: first.is_none(),
            replay,
            framing,
            first,
        })
    }
}

impl Receiver for PlcReplay {
    fn framing(&self) -> Framing {
        self.framing
    }
    fn next(&mut self, _timeout: Duration) -> std::io::Result<Option<Chunk>> {
        let next = match self.first.take() {
            Some(c) => Some(c),
            None => self
                .replay
                .next_chunk()
                .transpose()
                .map_err(|e| std::io::Error::other(e.to_string()))?,
        };
        match next {
            Some(c) => Ok(Some(Chunk {
                bytes: c.bytes,
                from: None,
                t_rx_ns: Some(c.t_ns),
            })),
            None => {
                self.ended = true;
                Ok(None)
            }
        }
    }
    fn local_addr(&self) -> Option<std::net::SocketAddr> {
        None
    }
    fn ended(&self) -> bool {
        self.ended
    }
}

//! Recordings of agvloc: bus messages and raw device traffic with their times, in MCAP files.
//!
//! [`Recorder`] writes chunked, compressed MCAP, holding messages for a short reorder window so
//! that the file is in log-time order even when several sources are polled in turn. It is
//! crash-safe: every chunk is built in memory and written whole (no length placeholder is ever
//! left in the file), and at least every `flush_interval` of log time (or of host time, through
//! [`Recorder::tick`]) the current chunk is closed, written and `fsync`ed, so a `kill -9` or a
//! power cut loses at most that interval plus the reorder window. [`Reader`] streams a file record
//! by record (a multi-gigabyte recording is never loaded whole), stops cleanly after the last
//! complete chunk of a file cut short, and skips (and counts) damaged chunks instead of giving up
//! on the rest of the file; [`recover`] writes a clean, indexed copy of a damaged file. The layout
//! of agvloc's channels is documented in `docs/recording.md`.
#![forbid(unsafe_code)]

use agvloc_bus::clock::{Clock, ManualClock};
use mcap::records::{op, MessageHeader, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::{BTreeMap, BinaryHeap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, BufWriter, Cursor, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The MCAP profile name of agvloc recordings.
pub const PROFILE: &str = "agvloc";
/// Message encoding of raw device traffic channels: the bytes as they crossed the wire.
pub const RAW_ENCODING: &str = "application/octet-stream";

/// Errors of recording and reading, each naming the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The file could not be created, opened, read or written (the reason follows in the chain).
    #[error("{path}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The MCAP library refused a record or the file is not valid MCAP.
    #[error("{path}: {what}: {reason}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// What was being done.
        what: &'static str,
        /// What the library said.
        reason: String,
    },
    /// A message names a channel the file never declared.
    #[error(
        "{path}: message {sequence} refers to channel {channel}, which is not declared before it"
    )]
    UnknownChannel {
        /// The file.
        path: PathBuf,
        /// The channel id.
        channel: u16,
        /// The message's sequence number.
        sequence: u32,
    },
}

/// A schema: how the messages of a channel are laid out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    /// Schema name (the payload type, `agvloc.VisionPose`).
    pub name: String,
    /// Schema encoding (`agvloc.wire.v1`: the data is a JSON description of the layout).
    pub encoding: String,
    /// The schema itself.
    pub data: Vec<u8>,
}

/// A channel of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    /// Topic: a bus topic (`vision/pose`) or a raw device stream (`raw/plc/rx`).
    pub topic: String,
    /// Message encoding (`agvloc.wire.v1`, or [`RAW_ENCODING`]).
    pub message_encoding: String,
    /// Free-form metadata (device, port, direction…).
    pub metadata: BTreeMap<String, String>,
    /// The schema, if the messages have one.
    pub schema: Option<Schema>,
}

/// The recording channel of a bus topic (`docs/recording.md`): message encoding and schema
/// `agvloc.wire.v1`, the schema being the topic's layout as JSON.
pub fn bus_channel(topic: &str) -> Result<Channel, agvloc_bus::BusError> {
    use agvloc_bus::dynamic::{schema_json, schema_name, WIRE_ENCODING};
    Ok(Channel {
        topic: topic.to_owned(),
        message_encoding: WIRE_ENCODING.to_owned(),
        metadata: BTreeMap::from([("source".to_owned(), "bus".to_owned())]),
        schema: Some(Schema {
            name: schema_name(topic)?.to_owned(),
            encoding: WIRE_ENCODING.to_owned(),
            data: schema_json(topic)?.to_string().into_bytes(),
        }),
    })
}

/// The current schema of a channel recorded with an older layout of its topic: `vision/pose`
/// as `agvloc.VisionPose` (version 1, before the target and camera ids).
fn upgraded_schema(topic: &str, encoding: &str, schema: &Option<Schema>) -> Option<Schema> {
    use agvloc_bus::dynamic::WIRE_ENCODING;
    use agvloc_bus::payload::vision_pose_v1;
    let old = schema.as_ref()?;
    (topic == "vision/pose"
        && encoding == WIRE_ENCODING
        && old.encoding == WIRE_ENCODING
        && old.name == vision_pose_v1::TYPE_NAME)
        .then(|| bus_channel(topic).ok()?.schema)
        .flatten()
}

/// Compression of chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// zstd: smaller files.
    Zstd,
    /// lz4: cheaper on the CPU.
    Lz4,
    /// Uncompressed.
    None,
}

impl std::str::FromStr for Compression {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "zstd" => Ok(Self::Zstd),
            "lz4" => Ok(Self::Lz4),
            "none" => Ok(Self::None),
            _ => Err(format!("unknown compression {s:?}: use zstd, lz4 or none")),
        }
    }
}

/// Settings of a [`Recorder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// A chunk is closed once it holds this many bytes (before compression).
    pub chunk_bytes: u64,
    /// Messages are held this long (log time, ns) to be written in time order.
    pub reorder_window_ns: u64,
    /// The current chunk is closed and flushed to the file at least this often (log time, ns):
    /// the most a crash can lose, beside the reorder window.
    pub flush_interval_ns: u64,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            chunk_bytes: 4 << 20,
            reorder_window_ns: 100_000_000,
            flush_interval_ns: 1_000_000_000,
        }
    }
}

/// Counters of a finished recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordStats {
    /// Messages written.
    pub messages: u64,
    /// Messages that arrived later than the reorder window and were written out of order.
    pub late: u64,
    /// Bytes of message data written (before compression).
    pub message_bytes: u64,
}

/// The handle of a channel added to a [`Recorder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ChannelId(u16);

#[derive(Debug, PartialEq, Eq)]
struct Pending {
    log_time_ns: u64,
    order: u64,
    channel: u16,
    publish_time_ns: u64,
    data: Vec<u8>,
}

impl Ord for Pending {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        // BinaryHeap is a max-heap: invert so the earliest (then first-arrived) pops first.
        (other.log_time_ns, other.order).cmp(&(self.log_time_ns, self.order))
    }
}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

/// Writes a recording.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    /// The same file, to `fsync` it after each chunk.
    file: File,
    path: PathBuf,
    options: RecorderOptions,
    sequences: HashMap<u16, u32>,
    pending: BinaryHeap<Pending>,
    order: u64,
    newest_ns: u64,
    last_written_ns: u64,
    last_flush_ns: Option<u64>,
    order_at_tick: u64,
    last_arrival_ns: u64,
    last_tick_flush_ns: Option<u64>,
    stats: RecordStats,
}

impl Recorder {
    /// Creates (or replaces) the file at `path`.
    pub fn create(path: impl AsRef<Path>, options: RecorderOptions) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| RecordError::Io {
            path: path.clone(),
            source,
        };
        let file = File::create(&path).map_err(io)?;
        let sync_handle = file.try_clone().map_err(io)?;
        let compression = match options.compression {
            Compression::Zstd => Some(mcap::Compression::Zstd),
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::None => None,
        };
        let writer = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("agvloc-record ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .chunk_size(Some(options.chunk_bytes))
            // Build each chunk in memory and write it whole: with seeking, the writer streams a
            // chunk behind a placeholder length and patches it at the end, and a crash in
            // between leaves a record no reader can step over.
            .disable_seeking(true)
            .create(BufWriter::new(file))
            .map_err(|e| RecordError::Mcap {
                path: path.clone(),
                what: "cannot start the file",
                reason: e.to_string(),
            })?;
        let mut rec = Self {
            writer,
            file: sync_handle,
            path,
            options,
            sequences: HashMap::new(),
            pending: BinaryHeap::new(),
            order: 0,
            newest_ns: 0,
            last_written_ns: 0,
            last_flush_ns: None,
            order_at_tick: 0,
            last_arrival_ns: 0,
            last_tick_flush_ns: None,
            stats: RecordStats::default(),
        };
        // The magic and the header are on disk before anything else happens: a recorder killed
        // at once still leaves a file that reads as an empty, truncated recording.
        rec.flush_chunk()?;
        Ok(rec)
    }

    fn mcap_err(&self, what: &'static str) -> impl Fn(mcap::McapError) -> RecordError + '_ {
        move |e| RecordError::Mcap {
            path: self.path.clone(),
            what,
            reason: e.to_string(),
        }
    }

    /// Declares a channel and returns its handle.
    pub fn add_channel(&mut self, channel: &Channel) -> Result<ChannelId, RecordError> {
        let schema_id = match &channel.schema {
            Some(s) => {
                let r = self.writer.add_schema(&s.name, &s.encoding, &s.data);
                r.map_err(self.mcap_err("cannot add a schema"))?
            }
            None => 0,
        };
        let r = self.writer.add_channel(
            schema_id,
            &channel.topic,
            &channel.message_encoding,
            &channel.metadata,
        );
        let id = r.map_err(self.mcap_err("cannot add a channel"))?;
        // Declarations go to the file at once, in a chunk of their own, ahead of the messages
        // that need them.
        self.flush_chunk()?;
        Ok(ChannelId(id))
    }

    /// Adds a message with its log time (when it became available, host ns) and publish time.
    pub fn write(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: Vec<u8>,
    ) -> Result<(), RecordError> {
        self.order += 1;
        self.newest_ns = self.newest_ns.max(log_time_ns);
        self.pending.push(Pending {
            log_time_ns,
            order: self.order,
            channel: channel.0,
            publish_time_ns,
            data,
        });
        let horizon = self
            .newest_ns
            .saturating_sub(self.options.reorder_window_ns);
        while self
            .pending
            .peek()
            .is_some_and(|p| p.log_time_ns <= horizon)
        {
            if let Some(p) = self.pending.pop() {
                self.write_now(p)?;
            }
        }
        Ok(())
    }

    fn write_now(&mut self, p: Pending) -> Result<(), RecordError> {
        if p.log_time_ns < self.last_written_ns {
            self.stats.late += 1;
        }
        self.last_written_ns = self.last_written_ns.max(p.log_time_ns);
        let seq = self.sequences.entry(p.channel).or_insert(0);
        let header = MessageHeader {
            channel_id: p.channel,
            sequence: *seq,
            log_time: p.log_time_ns,
            publish_time: p.publish_time_ns,
        };
        *seq = seq.wrapping_add(1);
        let r = self.writer.write_to_known_channel(&header, &p.data);
        r.map_err(self.mcap_err("cannot write a message"))?;
        self.stats.messages += 1;
        self.stats.message_bytes += p.data.len() as u64;
        let due = match self.last_flush_ns {
            None => {
                self.last_flush_ns = Some(p.log_time_ns);
                false
            }
            Some(t) => p.log_time_ns.saturating_sub(t) >= self.options.flush_interval_ns,
        };
        if due {
            self.last_flush_ns = Some(p.log_time_ns);
            self.flush_chunk()?;
        }
        Ok(())
    }

    /// Closes the current chunk, pushes it to the file and `fsync`s the file.
    fn flush_chunk(&mut self) -> Result<(), RecordError> {
        let r = self.writer.flush();
        r.map_err(self.mcap_err("cannot flush"))?;
        self.file.sync_data().map_err(|source| RecordError::Io {
            path: self.path.clone(),
            source,
        })
    }

    /// Called regularly with the host time (any clock that moves with real time) whether or
    /// not messages came: once no message has arrived for a reorder window, what is held is
    /// written; at least every flush interval the chunk is closed, written and synced. So a
    /// quiet recording is as safe as a busy one. (Log times are not compared with `now_ns`: a
    /// replay's messages carry times from the past.)
    pub fn tick(&mut self, now_ns: u64) -> Result<(), RecordError> {
        if self.order != self.order_at_tick {
            self.order_at_tick = self.order;
            self.last_arrival_ns = now_ns;
        }
        if now_ns.saturating_sub(self.last_arrival_ns) >= self.options.reorder_window_ns {
            while let Some(p) = self.pending.pop() {
                self.write_now(p)?;
            }
        }
        let last = *self.last_tick_flush_ns.get_or_insert(now_ns);
        if now_ns.saturating_sub(last) >= self.options.flush_interval_ns {
            self.last_tick_flush_ns = Some(now_ns);
            self.flush_chunk()?;
        }
        Ok(())
    }

    /// Writes everything still held and flushes it to the file (messages still within the
    /// reorder window are written now). The recording stays open.
    pub fn sync(&mut self) -> Result<(), RecordError> {
        while let Some(p) = self.pending.pop() {
            self.write_now(p)?;
        }
        self.flush_chunk()
    }

    /// Writes everything held, the summary and the footer, and closes the file.
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        self.sync()?;
        let r = self.writer.finish();
        r.map_err(self.mcap_err("cannot finish the file"))?;
        let Self {
            writer,
            file,
            path,
            stats,
            ..
        } = self;
        let mut inner = writer.into_inner();
        let io = |source| RecordError::Io {
            path: path.clone(),
            source,
        };
        std::io::Write::flush(&mut inner).map_err(io)?;
        file.sync_all().map_err(io)?;
        Ok(stats)
    }
}

/// A recorded message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recorded {
    /// Its channel.
    pub channel: Arc<Channel>,
    /// MCAP sequence number within the channel.
    pub sequence: u32,
    /// When it became available (host ns).
    pub log_time_ns: u64,
    /// When it was published (host ns).
    pub publish_time_ns: u64,
    /// Its bytes.
    pub data: Vec<u8>,
}

/// How a read ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReadEnd {
    /// Still reading.
    NotYet,
    /// The file ended properly (its data section closed by a DataEnd or footer record).
    Complete,
    /// The file was cut short (a crash, a power cut, or a recording still being written):
    /// everything up to the last complete chunk was read.
    Truncated,
}

/// What a read had to skip: damage found inside the file (a flipped bit, a torn write), as
/// opposed to a file that merely ends early ([`ReadEnd::Truncated`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Damage {
    /// Chunks whose CRC, compression or records were wrong: skipped whole.
    pub bad_chunks: u64,
    /// Records outside chunks that did not parse, or whose header was impossible.
    pub bad_records: u64,
    /// Bytes skipped while looking for the next intact record after damage.
    pub skipped_bytes: u64,
    /// Messages of a channel whose declaration was lost with a damaged chunk: skipped.
    pub orphaned_messages: u64,
}

impl Damage {
    /// Whether anything was skipped.
    pub fn any(&self) -> bool {
        *self != Self::default()
    }
}

/// The largest record (and the largest decompressed chunk) a reader accepts: larger than any
/// chunk agvloc writes (a few MiB, or one camera frame), small enough that a corrupt length
/// cannot make it allocate without bound.
pub const MAX_RECORD_BYTES: u64 = 256 << 20;

/// The most chunk candidates one resynchronisation decodes before it gives the rest of the
/// file up as unreadable (crafted input could otherwise make it decode forever).
pub const RESYNC_TRIES: u32 = 4096;

/// Anything a recording can be read from: a file, or bytes in memory.
pub trait Source: Read + Seek + Send {}
impl<T: Read + Seek + Send> Source for T {}

/// Opcode + length prefix of every MCAP record.
const RECORD_PREFIX: u64 = 9;

/// Reads a recording from start to end, one message at a time.
///
/// The reader walks the file record by record itself (rather than trusting the file to be
/// whole): a chunk that fails its CRC or does not decompress is skipped and counted in
/// [`Damage`], the reader resynchronises on the next intact chunk after a damaged record header,
/// and a file that simply stops (a crash mid-write) ends as [`ReadEnd::Truncated`] after its last
/// complete chunk. Memory stays bounded by [`MAX_RECORD_BYTES`] whatever the bytes say.
pub struct Reader {
    source: Box<dyn Source>,
    len: u64,
    pos: u64,
    path: PathBuf,
    schemas: HashMap<u16, Schema>,
    channels: HashMap<u16, Arc<Channel>>,
    /// Channels of an older layout, whose messages are upgraded as they are read.
    upgraded: std::collections::HashSet<u16>,
    queue: VecDeque<Recorded>,
    end: ReadEnd,
    damage: Damage,
}

impl Reader {
    /// Opens the file at `path`. An empty file (or `/dev/null`) or one that does not start with
    /// the MCAP magic is an error naming it.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| RecordError::Io {
            path: path.clone(),
            source,
        };
        let file = File::open(&path).map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        if !meta.is_file() {
            return Err(RecordError::Mcap {
                path,
                what: "not a recording",
                reason: "not a regular file".to_owned(),
            });
        }
        Self::from_source(Box::new(BufReader::new(file)), meta.len(), path)
    }

    /// Reads a recording held in memory; `name` stands for it in errors.
    pub fn from_bytes(bytes: Vec<u8>, name: &str) -> Result<Self, RecordError> {
        let len = bytes.len() as u64;
        Self::from_source(Box::new(Cursor::new(bytes)), len, PathBuf::from(name))
    }

    fn from_source(
        mut source: Box<dyn Source>,
        len: u64,
        path: PathBuf,
    ) -> Result<Self, RecordError> {
        if len == 0 {
            return Err(RecordError::Mcap {
                path,
                what: "not a recording",
                reason: "the file is empty".to_owned(),
            });
        }
        let mut magic = [0u8; 8];
        if len < magic.len() as u64
            || source.read_exact(&mut magic).is_err()
            || magic[..] != *mcap::MAGIC
        {
            return Err(RecordError::Mcap {
                path,
                what: "not a recording",
                reason: "it does not start with the MCAP magic".to_owned(),
            });
        }
        Ok(Self {
            source,
            len,
            pos: magic.len() as u64,
            path,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            upgraded: std::collections::HashSet::new(),
            queue: VecDeque::new(),
            end: ReadEnd::NotYet,
            damage: Damage::default(),
        })
    }

    /// How the read ended (after the iterator returned `None`).
    pub fn end(&self) -> &ReadEnd {
        &self.end
    }

    /// What was skipped so far.
    pub fn damage(&self) -> Damage {
        self.damage
    }

    /// Bytes of the file walked so far (for progress).
    pub fn bytes_read(&self) -> u64 {
        self.pos.min(self.len)
    }

    /// The channels seen so far, by id.
    pub fn channels(&self) -> impl Iterator<Item = &Arc<Channel>> {
        self.channels.values()
    }

    fn io_err(&self, source: std::io::Error) -> RecordError {
        RecordError::Io {
            path: self.path.clone(),
            source,
        }
    }

    /// Reads `n` bytes at `at` (bounded by the file's length, checked by the caller).
    fn read_at(&mut self, at: u64, n: u64) -> Result<Vec<u8>, RecordError> {
        self.source
            .seek(SeekFrom::Start(at))
            .map_err(|e| self.io_err(e))?;
        let mut buf = vec![0u8; n as usize];
        self.source
            .read_exact(&mut buf)
            .map_err(|e| self.io_err(e))?;
        Ok(buf)
    }

    /// The opcode and length of the record at `at`, if the file holds a whole prefix there.
    fn prefix_at(&mut self, at: u64) -> Result<Option<(u8, u64)>, RecordError> {
        if self.len.saturating_sub(at) < RECORD_PREFIX {
            return Ok(None);
        }
        let p = self.read_at(at, RECORD_PREFIX)?;
        let mut len = [0u8; 8];
        len.copy_from_slice(&p[1..9]);
        Ok(Some((p[0], u64::from_le_bytes(len))))
    }

    /// Whether a record of `len` bytes fits in the file after its prefix at `at`.
    fn fits(&self, at: u64, len: u64) -> bool {
        len <= MAX_RECORD_BYTES && at + RECORD_PREFIX + len <= self.len
    }

    /// One step: the record at `pos`.
    fn step(&mut self) -> Result<(), RecordError> {
        let Some((opcode, len)) = self.prefix_at(self.pos)? else {
            self.end = ReadEnd::Truncated;
            return Ok(());
        };
        if !(op::HEADER..=op::DATA_END).contains(&opcode) || !self.fits(self.pos, len) {
            if self.resync()? {
                self.damage.bad_records += 1;
            }
            return Ok(());
        }
        let body = self.read_at(self.pos + RECORD_PREFIX, len)?;
        // A record that fails is not stepped over by its own length (the length may be what
        // was damaged): the reader looks for the next intact chunk after its start.
        let good = match opcode {
            op::CHUNK => {
                let ok = self.chunk(opcode, len, &body).is_ok();
                self.damage.bad_chunks += u64::from(!ok);
                ok
            }
            op::SCHEMA | op::CHANNEL | op::MESSAGE => match mcap::parse_record(opcode, &body) {
                Ok(r) => {
                    self.record(r);
                    true
                }
                Err(_) => {
                    self.damage.bad_records += 1;
                    false
                }
            },
            op::DATA_END | op::FOOTER => {
                self.end = ReadEnd::Complete;
                true
            }
            _ => true, // header, indexes, statistics, metadata, attachments: not needed
        };
        if good {
            self.pos += RECORD_PREFIX + len;
        } else {
            self.resync()?;
        }
        Ok(())
    }

    /// Whether the file ends with a footer record and the end magic (a finished recording).
    fn has_footer(&mut self) -> Result<bool, RecordError> {
        const FOOTER_RECORD: u64 = RECORD_PREFIX + 20;
        let tail = FOOTER_RECORD + 8;
        if self.len < tail {
            return Ok(false);
        }
        let b = self.read_at(self.len - tail, tail)?;
        Ok(b[0] == op::FOOTER && b[1..9] == 20u64.to_le_bytes() && b[29..] == *mcap::MAGIC)
    }

    /// After a record that cannot be right: look for the next intact chunk (or, in a finished
    /// file, the end of the data section). Returns whether one was found; if none, the file
    /// was cut in its last record. The work is bounded: at most [`RESYNC_TRIES`] candidates are
    /// decoded, and a chunk without a CRC is not taken for an intact one.
    fn resync(&mut self) -> Result<bool, RecordError> {
        const WINDOW: u64 = 1 << 20;
        let from = self.pos;
        let mut at = from + 1;
        let mut tries = 0;
        let finished = self.has_footer()?;
        while at + RECORD_PREFIX <= self.len && tries < RESYNC_TRIES {
            let block = self.read_at(at, WINDOW.min(self.len - at))?;
            for (i, &b) in block.iter().enumerate() {
                if !(b == op::CHUNK || (b == op::DATA_END && finished)) {
                    continue;
                }
                let cand = at + i as u64;
                let Some((opcode, len)) = self.prefix_at(cand)? else {
                    break;
                };
                if !self.fits(cand, len) || (opcode == op::DATA_END && len != 4) {
                    continue;
                }
                let found = if opcode == op::CHUNK {
                    // Chunk header: start, end, uncompressed size (u64 each), then the CRC.
                    if len < 28 {
                        continue;
                    }
                    tries += 1;
                    if tries > RESYNC_TRIES {
                        break;
                    }
                    let body = self.read_at(cand + RECORD_PREFIX, len)?;
                    body[24..28] != [0, 0, 0, 0] && self.chunk(opcode, len, &body).is_ok()
                } else {
                    true
                };
                if found {
                    self.damage.skipped_bytes += cand - from;
                    self.pos = cand + RECORD_PREFIX + len;
                    if opcode == op::DATA_END {
                        self.end = ReadEnd::Complete;
                    }
                    return Ok(true);
                }
            }
            at += block.len() as u64;
        }
        self.end = ReadEnd::Truncated;
        Ok(false)
    }

    /// Decodes one chunk record (checking its CRC before anything in it is used) and queues its
    /// messages. Nothing of a chunk that fails is kept.
    fn chunk(&mut self, opcode: u8, len: u64, body: &[u8]) -> Result<(), ()> {
        // The chunk's own layout must fill its record exactly: start, end, uncompressed size
        // (u64 each), CRC (u32), compression (u32-prefixed string), records (u64-prefixed).
        // A record length that was damaged would otherwise carry the bytes after it along.
        let u32_at = |i: usize| {
            body.get(i..i + 4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        };
        let clen = u32_at(28).ok_or(())? as u64;
        let at = 32 + clen;
        let records = body
            .get(at as usize..at as usize + 8)
            .ok_or(())?
            .iter()
            .rev()
            .fold(0u64, |a, b| (a << 8) | u64::from(*b));
        if at.checked_add(8).and_then(|v| v.checked_add(records)) != Some(len) {
            return Err(());
        }
        let options = LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_RECORD_BYTES as usize);
        let mut reader = LinearReader::new_with_options(options);
        let mut prefix = [0u8; RECORD_PREFIX as usize];
        prefix[0] = opcode;
        prefix[1..].copy_from_slice(&len.to_le_bytes());
        let mut input = prefix.iter().chain(body.iter()).copied();
        let mut records = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.map_err(|_| ())? {
                LinearReadEvent::ReadRequest(n) => {
                    let buf = reader.insert(n);
                    let mut k = 0;
                    for slot in buf.iter_mut() {
                        match input.next() {
                            Some(b) => *slot = b,
                            None => break,
                        }
                        k += 1;
                    }
                    reader.notify_read(k);
                }
                LinearReadEvent::Record { data, opcode } => {
                    let r = mcap::parse_record(opcode, data).map_err(|_| ())?;
                    records.push(r.into_owned());
                }
            }
        }
        for r in records {
            self.record(r);
        }
        Ok(())
    }

    fn record(&mut self, record: Record<'_>) {
        match record {
            Record::Schema { header, data } => {
                self.schemas.insert(
                    header.id,
                    Schema {
                        name: header.name,
                        encoding: header.encoding,
                        data: data.into_owned(),
                    },
                );
            }
            Record::Channel(c) => {
                let mut schema = self.schemas.get(&c.schema_id).cloned();
                // An older layout of a topic is read as the current one (docs/recording.md).
                if let Some(current) = upgraded_schema(&c.topic, &c.message_encoding, &schema) {
                    schema = Some(current);
                    self.upgraded.insert(c.id);
                } else {
                    self.upgraded.remove(&c.id);
                }
                self.channels.insert(
                    c.id,
                    Arc::new(Channel {
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                        metadata: c.metadata,
                        schema,
                    }),
                );
            }
            Record::Message { header, data } => {
                let Some(channel) = self.channels.get(&header.channel_id) else {
                    self.damage.orphaned_messages += 1;
                    return;
                };
                let data = if self.upgraded.contains(&header.channel_id) {
                    // A message of another length is left as it is: decoding it says so.
                    agvloc_bus::payload::vision_pose_v1::upgrade(&data)
                        .unwrap_or_else(|| data.into_owned())
                } else {
                    data.into_owned()
                };
                self.queue.push_back(Recorded {
                    channel: channel.clone(),
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    publish_time_ns: header.publish_time,
                    data,
                });
            }
            _ => {}
        }
    }

    fn next_message(&mut self) -> Result<Option<Recorded>, RecordError> {
        loop {
            if let Some(m) = self.queue.pop_front() {
                return Ok(Some(m));
            }
            if self.end != ReadEnd::NotYet {
                return Ok(None);
            }
            self.step()?;
        }
    }
}

impl Iterator for Reader {
    type Item = Result<Recorded, RecordError>;
    fn next(&mut self) -> Option<Self::Item> {
        match self.next_message() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => None,
            Err(e) => {
                // An I/O error: nothing more can be read.
                self.queue.clear();
                self.end = ReadEnd::Truncated;
                Some(Err(e))
            }
        }
    }
}

/// What [`recover`] found and wrote.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Recovery {
    /// Messages written to the clean file.
    pub messages: u64,
    /// Whether the damaged file ended properly.
    pub was_complete: bool,
    /// What had to be skipped.
    pub damage: Damage,
}

/// Writes a clean, indexed, finished recording at `out` from whatever of `input` can be read
/// (a file cut short by a crash, or one with damaged chunks). The new file is written beside
/// `out` and renamed over it only once it is complete, so `out` is never left half-written.
pub fn recover(input: &Path, out: &Path) -> Result<Recovery, RecordError> {
    let mut reader = Reader::open(input)?;
    let tmp = temporary_beside(out);
    let result = (|| {
        let mut rec = Recorder::create(
            &tmp,
            RecorderOptions {
                reorder_window_ns: 0,
                ..Default::default()
            },
        )?;
        let mut ids: HashMap<*const Channel, ChannelId> = HashMap::new();
        let mut messages = 0u64;
        for m in reader.by_ref() {
            let m = m?;
            let key = Arc::as_ptr(&m.channel);
            let id = match ids.get(&key) {
                Some(id) => *id,
                None => {
                    let id = rec.add_channel(&m.channel)?;
                    ids.insert(key, id);
                    id
                }
            };
            rec.write(id, m.log_time_ns, m.publish_time_ns, m.data)?;
            messages += 1;
        }
        rec.finish()?;
        Ok::<_, RecordError>(messages)
    })();
    let messages = match result {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    std::fs::rename(&tmp, out).map_err(|source| RecordError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    Ok(Recovery {
        messages,
        was_complete: reader.end() == &ReadEnd::Complete,
        damage: reader.damage(),
    })
}

/// A temporary name in the same folder as `path` (so that a rename over `path` is atomic).
fn temporary_beside(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "recording".to_owned());
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

/// Replays a recording in time order through a replay clock: before each message is handed
/// out, the clock is set to its log time, so that everything downstream runs on message time.
/// At `speed` > 0 messages are also paced against the host clock (2 = twice real time); at 0
/// they come as fast as they are asked for.
pub struct Replayer {
    reader: Reader,
    speed: f64,
    clock: Arc<ManualClock>,
    host: Arc<dyn Clock>,
    start: Option<(u64, u64)>,
}

impl Replayer {
    /// Replays `reader` at `speed`, driving `clock`; pacing reads `host`.
    pub fn new(reader: Reader, speed: f64, clock: Arc<ManualClock>, host: Arc<dyn Clock>) -> Self {
        Self {
            reader,
            speed: if speed.is_finite() {
                speed.max(0.0)
            } else {
                0.0
            },
            clock,
            host,
            start: None,
        }
    }

    /// The reader (for [`Reader::end`] and [`Reader::bytes_read`]).
    pub fn reader(&self) -> &Reader {
        &self.reader
    }

    /// The next message, once it is due. `sleep` is called with how long to wait and returns
    /// `false` to stop the replay (a signal).
    pub fn next_message(
        &mut self,
        sleep: &mut dyn FnMut(std::time::Duration) -> bool,
    ) -> Option<Result<Recorded, RecordError>> {
        let m = match self.reader.next()? {
            Ok(m) => m,
            Err(e) => return Some(Err(e)),
        };
        if self.speed > 0.0 {
            let (t0, h0) = *self
                .start
                .get_or_insert((m.log_time_ns, self.host.now_ns()));
            let due = h0 + (m.log_time_ns.saturating_sub(t0) as f64 / self.speed) as u64;
            let now = self.host.now_ns();
            if due > now && !sleep(std::time::Duration::from_nanos(due - now)) {
                return None;
            }
        }
        self.clock.set_ns(m.log_time_ns);
        Some(Ok(m))
    }
}

/// The tests' scratch directories (shared with the workspace's integration tests).
#[cfg(test)]
#[path = "../../../tests/common/scratch.rs"]
mod scratch;

#[cfg(test)]
mod tests {
    use super::*;

    fn channel(topic: &str) -> Channel {
        Channel {
            topic: topic.to_owned(),
            message_encoding: RAW_ENCODING.to_owned(),
            metadata: BTreeMap::from([("device".to_owned(), "test".to_owned())]),
            schema: Some(Schema {
                name: "bytes".to_owned(),
                encoding: "none".to_owned(),
                data: b"{}".to_vec(),
            }),
        }
    }

    /// `name` in a scratch directory of its own (removed when the first is dropped).
    fn tmp(name: &str) -> (crate::scratch::Scratch, PathBuf) {
        let dir = crate::scratch::scratch_dir(&format!("record-{name}"));
        let path = dir.join(name);
        (dir, path)
    }

    fn read_all(path: &Path) -> (Vec<(String, u64, Vec<u8>)>, ReadEnd) {
        let mut r = Reader::open(path).unwrap();
        let mut out = Vec::new();
        for m in r.by_ref() {
            let m = m.unwrap();
            out.push((m.channel.topic.clone(), m.log_time_ns, m.data));
        }
        (out, r.end().clone())
    }

    #[test]
    fn messages_come_back_in_time_order_with_their_channels() {
        let (_path_dir, path) = tmp("order.mcap");
        let mut rec = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        let b = rec.add_channel(&channel("b")).unwrap();
        // Polled in turn: b's message of t=5 arrives after a's of t=10.
        rec.write(a, 10, 10, vec![1]).unwrap();
        rec.write(b, 5, 5, vec![2]).unwrap();
        rec.write(a, 20, 20, vec![3]).unwrap();
        let stats = rec.finish().unwrap();
        assert_eq!(stats.messages, 3);
        assert_eq!(stats.late, 0);
        let (msgs, end) = read_all(&path);
        assert_eq!(end, ReadEnd::Complete);
        let got: Vec<_> = msgs
            .iter()
            .map(|(t, l, d)| (t.as_str(), *l, d[0]))
            .collect();
        assert_eq!(got, vec![("b", 5, 2), ("a", 10, 1), ("a", 20, 3)]);
    }

    #[test]
    fn a_truncated_file_reads_up_to_its_last_complete_chunk() {
        let (_path_dir, path) = tmp("cut.mcap");
        let opts = RecorderOptions {
            flush_interval_ns: 10,
            reorder_window_ns: 0,
            ..Default::default()
        };
        let mut rec = Recorder::create(&path, opts).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        for k in 0..100u64 {
            rec.write(a, k * 10, k * 10, vec![k as u8; 1000]).unwrap();
        }
        rec.finish().unwrap();
        let full = std::fs::read(&path).unwrap();
        let (all, _) = read_all(&path);
        assert_eq!(all.len(), 100);
        let mut seen_partial = false;
        for cut in (8..full.len()).step_by(97) {
            let (_cut_path_dir, cut_path) = tmp(&format!("cut-{cut}.mcap"));
            std::fs::write(&cut_path, &full[..cut]).unwrap();
            let mut r = Reader::open(&cut_path).unwrap();
            let mut n = 0;
            for m in r.by_ref() {
                match m {
                    Ok(m) => {
                        assert_eq!(m.data, all[n].2, "a prefix of the messages, unchanged");
                        n += 1;
                    }
                    Err(e) => panic!("cut at {cut}: {e}"),
                }
            }
            // A cut in the summary, after the data section closed, loses nothing.
            let whole = r.end() == &ReadEnd::Complete && n == 100;
            assert!(whole || r.end() == &ReadEnd::Truncated, "cut at {cut}");
            seen_partial |= n > 0 && n < 100;
            std::fs::remove_file(&cut_path).unwrap();
        }
        assert!(seen_partial);
    }

    #[test]
    fn replay_drives_the_replay_clock_and_paces_by_log_time() {
        let (_path_dir, path) = tmp("pace.mcap");
        let mut rec = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        for t in [1_000_000_000u64, 1_500_000_000, 3_500_000_000] {
            rec.write(a, t, t, vec![0]).unwrap();
        }
        rec.finish().unwrap();

        // At twice real time against a host clock that moves only when the replay sleeps.
        let host = Arc::new(ManualClock::new(50));
        let clock = Arc::new(ManualClock::new(0));
        let mut r = Replayer::new(
            Reader::open(&path).unwrap(),
            2.0,
            clock.clone(),
            host.clone(),
        );
        let mut slept = Vec::new();
        let mut sleep = |d: std::time::Duration| {
            slept.push(d.as_nanos() as u64);
            host.advance_ns(d.as_nanos() as u64);
            true
        };
        let mut seen = Vec::new();
        while let Some(m) = r.next_message(&mut sleep) {
            let m = m.unwrap();
            assert_eq!(
                clock.now_ns(),
                m.log_time_ns,
                "the clock stands at the message"
            );
            seen.push(m.log_time_ns);
        }
        assert_eq!(seen, [1_000_000_000, 1_500_000_000, 3_500_000_000]);
        assert_eq!(slept, [250_000_000, 1_000_000_000], "log-time gaps halved");

        // At speed 0 nothing sleeps; a `false` from sleep stops a paced replay.
        let mut r = Replayer::new(
            Reader::open(&path).unwrap(),
            0.0,
            clock.clone(),
            host.clone(),
        );
        let mut never = |_: std::time::Duration| -> bool { panic!("no pacing at speed 0") };
        assert_eq!(std::iter::from_fn(|| r.next_message(&mut never)).count(), 3);
        let mut r = Replayer::new(Reader::open(&path).unwrap(), 1.0, clock, host);
        let mut stop = |_: std::time::Duration| false;
        assert!(
            r.next_message(&mut stop).is_some(),
            "the first message is due at once"
        );
        assert!(r.next_message(&mut stop).is_none());
    }

    #[test]
    fn a_version_1_vision_pose_is_read_as_version_2() {
        use agvloc_bus::payload::{vision_pose_v1, MsgHeader, VisionPose};
        use agvloc_bus::wire::Wire;
        let (_path_dir, path) = tmp("v1.mcap");
        let mut rec = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let mut old = bus_channel("vision/pose").unwrap();
        old.schema.as_mut().unwrap().name = vision_pose_v1::TYPE_NAME.to_owned();
        let ch = rec.add_channel(&old).unwrap();
        let pose = VisionPose {
            x_m: 12.5,
            covariance: [1e-6; 9],
            leds_used: 16,
            frame_seq: 7,
            target_id: 9,
            camera_id: 9,
            ..VisionPose::default()
        };
        // Version 1's bytes: version 2's without its last 8.
        let mut bytes = MsgHeader {
            seq: 3,
            t_event_ns: 10,
            t_publish_ns: 11,
        }
        .to_wire();
        let v2 = pose.to_wire();
        bytes.extend_from_slice(&v2[..v2.len() - 8]);
        assert_eq!(bytes.len(), 24 + vision_pose_v1::PAYLOAD_BYTES);
        rec.write(ch, 10, 11, bytes.clone()).unwrap();
        rec.write(ch, 20, 21, vec![1, 2, 3]).unwrap();
        rec.finish().unwrap();
        let r = Reader::open(&path).unwrap();
        let got: Vec<Recorded> = r.into_iter().map(Result::unwrap).collect();
        let schema = got[0].channel.schema.as_ref().unwrap();
        assert_eq!(schema.name, "agvloc.VisionPose.v2");
        let (h, p) =
            agvloc_bus::dynamic::decode::<agvloc_bus::topic::VisionPoseTopic>(&got[0].data)
                .unwrap();
        assert_eq!((h.seq, p.x_m, p.frame_seq), (3, 12.5, 7));
        assert_eq!((p.target_id, p.camera_id), (0, 0), "not known in version 1");
        // A message of neither length is left alone, for the decoder to refuse.
        assert_eq!(got[1].data, vec![1, 2, 3]);
    }

    #[test]
    fn garbage_and_empty_files_are_errors_naming_the_file() {
        let (_path_dir, path) = tmp("garbage.mcap");
        std::fs::write(&path, b"this is not an mcap file at all").unwrap();
        let e = Reader::open(&path).err().unwrap();
        assert!(e.to_string().contains("garbage.mcap"), "{e}");
        let missing = Reader::open(tmp("missing.mcap").1).err().unwrap();
        assert!(missing.to_string().contains("missing.mcap"));
        let (_empty_dir, empty) = tmp("empty.mcap");
        std::fs::write(&empty, b"").unwrap();
        let e = Reader::open(&empty).err().unwrap().to_string();
        assert!(e.contains("empty.mcap") && e.contains("empty"), "{e}");
        let e = Reader::open("/dev/null").err().unwrap().to_string();
        assert!(e.contains("/dev/null") && e.contains("regular file"), "{e}");
    }

    /// A recording of `n` messages of 1000 bytes each on two channels, one chunk per 10.
    /// A recording of `n` messages in many chunks, in its scratch directory (returned first:
    /// the file lives as long as it).
    #[allow(clippy::type_complexity)]
    fn chunky(
        name: &str,
        n: u64,
    ) -> (
        crate::scratch::Scratch,
        PathBuf,
        Vec<(String, u64, Vec<u8>)>,
    ) {
        let (dir, path) = tmp(name);
        let opts = RecorderOptions {
            flush_interval_ns: 95,
            reorder_window_ns: 0,
            ..Default::default()
        };
        let mut rec = Recorder::create(&path, opts).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        let b = rec.add_channel(&channel("b")).unwrap();
        for k in 0..n {
            let data: Vec<u8> = (0..1000).map(|i| (i as u64 * 7 + k) as u8).collect();
            rec.write(if k % 2 == 0 { a } else { b }, k * 10, k * 10, data)
                .unwrap();
        }
        rec.finish().unwrap();
        let (all, end) = read_all(&path);
        assert_eq!((all.len() as u64, end), (n, ReadEnd::Complete));
        (dir, path, all)
    }

    #[test]
    fn a_flipped_bit_costs_one_chunk_not_the_file() {
        let (_dir, path, all) = chunky("flip.mcap", 200);
        let full = std::fs::read(&path).unwrap();
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut partial = 0;
        for _ in 0..60 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let bit = rng % (full.len() as u64 * 8);
            let mut bytes = full.clone();
            bytes[(bit / 8) as usize] ^= 1 << (bit % 8);
            let mut r = Reader::from_bytes(bytes, "flipped.mcap").unwrap();
            let got: Vec<_> = r.by_ref().map(|m| m.unwrap()).collect();
            // What comes out is the original's messages, in order, unchanged (a subsequence).
            let mut it = all.iter();
            for m in &got {
                assert!(
                    it.any(|(t, l, d)| *t == m.channel.topic
                        && *l == m.log_time_ns
                        && *d == m.data),
                    "bit {bit}: a message that was not recorded"
                );
            }
            // At most the damaged chunk (10 or 11 messages) is lost, or the file's channel
            // declarations if the bit hit them.
            let d = r.damage();
            if got.len() < all.len() {
                partial += 1;
                assert!(
                    all.len() - got.len() <= 11 || d.orphaned_messages > 0,
                    "bit {bit}: lost {} messages, damage {d:?}",
                    all.len() - got.len()
                );
            }
        }
        assert!(partial > 0, "some flips hit message chunks");
    }

    #[test]
    fn a_damaged_chunk_length_costs_that_chunk_only() {
        // A length made longer (but still inside the file) must not swallow the chunks it
        // now spans: the reader resynchronises after the bad chunk's start.
        let (_dir, path, all) = chunky("length.mcap", 200);
        let mut bytes = std::fs::read(&path).unwrap();
        let mut at = 8usize;
        let mut chunks = Vec::new();
        while at + 9 <= bytes.len() {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
            if bytes[at] == op::CHUNK {
                chunks.push(at);
            }
            at += 9 + len;
        }
        let c = chunks[4];
        let len = u64::from_le_bytes(bytes[c + 1..c + 9].try_into().unwrap());
        bytes[c + 1..c + 9].copy_from_slice(&(len + 3000).to_le_bytes());
        let mut r = Reader::from_bytes(bytes, "length.mcap").unwrap();
        let got: Vec<_> = r.by_ref().map(|m| m.unwrap()).collect();
        assert!(r.damage().any());
        assert!(
            all.len() - got.len() <= 11,
            "lost {}",
            all.len() - got.len()
        );
        // In order, unchanged, nothing twice.
        let mut it = all.iter();
        for m in &got {
            assert!(
                it.any(|(t, l, d)| *t == m.channel.topic && *l == m.log_time_ns && *d == m.data)
            );
        }
        assert_eq!(r.end(), &ReadEnd::Complete);
    }

    #[test]
    fn a_half_written_chunk_ends_the_read_cleanly_after_the_last_whole_one() {
        // A chunk torn by a crash (its length is right but its bytes stop) behaves like a cut.
        let (_dir, path, all) = chunky("torn.mcap", 100);
        let full = std::fs::read(&path).unwrap();
        for cut in (8..full.len()).step_by(131) {
            let mut r = Reader::from_bytes(full[..cut].to_vec(), "torn.mcap").unwrap();
            let got: Vec<_> = r.by_ref().map(|m| m.unwrap()).collect();
            // Cut in the summary, after the data section closed: everything is there.
            let whole = r.end() == &ReadEnd::Complete && got.len() == all.len();
            assert!(whole || r.end() == &ReadEnd::Truncated, "cut at {cut}");
            assert!(!r.damage().any(), "a cut is not damage: {:?}", r.damage());
            for (m, want) in got.iter().zip(&all) {
                assert_eq!(m.data, want.2);
            }
        }
    }

    #[test]
    fn recover_writes_a_complete_file_with_everything_readable() {
        let (_dir, path, all) = chunky("damaged.mcap", 100);
        let full = std::fs::read(&path).unwrap();
        let (_cut_dir, cut) = tmp("damaged-cut.mcap");
        std::fs::write(&cut, &full[..full.len() * 2 / 3]).unwrap();
        let (before, end) = read_all(&cut);
        assert_eq!(end, ReadEnd::Truncated);
        let (_out_dir, out) = tmp("recovered.mcap");
        let r = recover(&cut, &out).unwrap();
        assert_eq!(r.messages, before.len() as u64);
        assert!(!r.was_complete);
        let (after, end) = read_all(&out);
        assert_eq!((after, end), (before.clone(), ReadEnd::Complete));
        assert!(before.len() > 10 && before.len() < all.len());
    }

    #[test]
    fn tick_keeps_the_order_of_messages_from_the_past() {
        // A replay's messages carry log times long before the host's now: ticking between
        // them must not write them out before the reorder window has had its chance.
        let (_path_dir, path) = tmp("past.mcap");
        let mut rec = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        let now = 1_000_000_000_000u64;
        rec.write(a, 2_000, 2_000, vec![2]).unwrap();
        rec.tick(now).unwrap();
        rec.write(a, 1_000, 1_000, vec![1]).unwrap();
        rec.tick(now + 1_000).unwrap();
        let stats = rec.finish().unwrap();
        assert_eq!(stats.late, 0);
        let (msgs, _) = read_all(&path);
        assert_eq!(msgs.iter().map(|m| m.2[0]).collect::<Vec<_>>(), [1, 2]);
    }

    #[test]
    fn a_quiet_recording_is_flushed_by_tick() {
        let (_path_dir, path) = tmp("quiet.mcap");
        let opts = RecorderOptions {
            flush_interval_ns: 1_000,
            reorder_window_ns: 100,
            ..Default::default()
        };
        let mut rec = Recorder::create(&path, opts).unwrap();
        let a = rec.add_channel(&channel("a")).unwrap();
        rec.write(a, 10, 10, vec![1; 10]).unwrap();
        rec.write(a, 20, 20, vec![2; 10]).unwrap();
        // Without a tick both are still held (the reorder window, the open chunk).
        let (seen, _) = read_all(&path);
        assert!(seen.is_empty());
        rec.tick(2_000).unwrap(); // they arrived by now: nothing older may still come...
        rec.tick(2_050).unwrap();
        assert!(read_all(&path).0.is_empty(), "...for a reorder window");
        rec.tick(2_100).unwrap(); // quiet for a window: written, but the chunk is open
        assert!(read_all(&path).0.is_empty());
        rec.tick(3_000).unwrap(); // a flush interval since the first tick
        let (seen, end) = read_all(&path);
        assert_eq!(
            (seen.len(), end),
            (2, ReadEnd::Truncated),
            "on disk, before finish"
        );
        std::mem::forget(rec); // as a crash would: no finish, the buffers lost
        assert_eq!(read_all(&path).0.len(), 2);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// What a SIGKILL or a power cut leaves is a prefix of the bytes written: any prefix of
        /// a recording of any messages reads back as a prefix of its messages, unchanged, with
        /// no error and nothing counted as damage; and once the recorder has ticked a flush
        /// interval past the last message, all of them are on disk while it is still open.
        #[test]
        fn any_prefix_of_a_recording_reads_as_a_prefix_of_its_messages(
            msgs in proptest::collection::vec((0u8..3, 0u64..400_000_000, 0usize..3000), 1..80),
            cuts in proptest::collection::vec(0.0f64..1.0, 8),
        ) {
            let (_path_dir, path) = tmp(&format!("prop-{}.mcap", msgs.len() * 7919 + msgs[0].2));
            let mut rec = Recorder::create(&path, RecorderOptions {
                flush_interval_ns: 50_000_000,
                ..Default::default()
            }).unwrap();
            let ids: Vec<_> = ["a", "b", "c"].iter().map(|t| rec.add_channel(&channel(t)).unwrap()).collect();
            let mut t = 0u64;
            for (i, (ch, dt, len)) in msgs.iter().enumerate() {
                t += dt;
                let data: Vec<u8> = (0..*len).map(|k| (k + i) as u8).collect();
                rec.write(ids[*ch as usize], t, t, data).unwrap();
            }
            rec.tick(0).unwrap();
            rec.tick(10_000_000_000).unwrap();
            rec.tick(20_000_000_000).unwrap();
            let (on_disk, end) = read_all(&path);
            proptest::prop_assert_eq!(on_disk.len(), msgs.len(), "all on disk before finish");
            proptest::prop_assert_eq!(end, ReadEnd::Truncated);
            rec.finish().unwrap();
            let full = std::fs::read(&path).unwrap();
            let (all, _) = read_all(&path);
            for c in cuts {
                let cut = 8 + ((full.len() - 8) as f64 * c) as usize;
                let mut r = Reader::from_bytes(full[..cut].to_vec(), "cut.mcap").unwrap();
                let got: Vec<_> = r.by_ref().collect::<Result<Vec<_>, _>>().unwrap();
                proptest::prop_assert!(!r.damage().any(), "{:?}", r.damage());
                proptest::prop_assert!(got.len() <= all.len());
                for (m, w) in got.iter().zip(&all) {
                    proptest::prop_assert_eq!(&m.data, &w.2);
                    proptest::prop_assert_eq!(m.log_time_ns, w.1);
                }
            }
            let _ = std::fs::remove_file(&path);
        }
    }
}

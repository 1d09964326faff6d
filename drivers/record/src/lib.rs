//! Recordings of agvloc: bus messages and raw device traffic with their times, in MCAP files.
//!
//! [`Recorder`] writes chunked, compressed MCAP, holding messages for a short reorder window so
//! that the file is in log-time order even when several sources are polled in turn. Every
//! `flush_interval` it closes the current chunk and flushes it to the file, so a recording cut
//! short by a crash stays readable up to its last complete chunk. [`Reader`] streams a file
//! record by record (a multi-gigabyte recording is never loaded whole) and stops cleanly at the
//! end of the last complete chunk of a truncated file. The layout of agvloc's channels is
//! documented in `docs/recording.md`.
#![forbid(unsafe_code)]

use agvloc_bus::clock::{Clock, ManualClock};
use mcap::records::{MessageHeader, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use std::collections::{BTreeMap, BinaryHeap, HashMap};
use std::fs::File;
use std::io::{BufWriter, Read};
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
    path: PathBuf,
    options: RecorderOptions,
    sequences: HashMap<u16, u32>,
    pending: BinaryHeap<Pending>,
    order: u64,
    newest_ns: u64,
    last_written_ns: u64,
    last_flush_ns: Option<u64>,
    stats: RecordStats,
}

impl Recorder {
    /// Creates (or replaces) the file at `path`.
    pub fn create(path: impl AsRef<Path>, options: RecorderOptions) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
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
            .create(BufWriter::new(file))
            .map_err(|e| RecordError::Mcap {
                path: path.clone(),
                what: "cannot start the file",
                reason: e.to_string(),
            })?;
        Ok(Self {
            writer,
            path,
            options,
            sequences: HashMap::new(),
            pending: BinaryHeap::new(),
            order: 0,
            newest_ns: 0,
            last_written_ns: 0,
            last_flush_ns: None,
            stats: RecordStats::default(),
        })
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

    /// Closes the current chunk and pushes it to the file.
    fn flush_chunk(&mut self) -> Result<(), RecordError> {
        let r = self.writer.flush();
        r.map_err(self.mcap_err("cannot flush"))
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
            path,
            stats,
            ..
        } = self;
        let mut inner = writer.into_inner();
        std::io::Write::flush(&mut inner).map_err(|source| RecordError::Io { path, source })?;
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
    /// The file ended properly (footer and end magic).
    Complete,
    /// The file was cut short (a crash): everything up to the last complete chunk was read.
    Truncated,
}

/// Reads a recording from start to end, one message at a time.
pub struct Reader {
    file: File,
    bytes_read: u64,
    path: PathBuf,
    reader: LinearReader,
    schemas: HashMap<u16, Schema>,
    channels: HashMap<u16, Arc<Channel>>,
    end: ReadEnd,
}

impl Reader {
    /// Opens the file at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, RecordError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| RecordError::Io {
            path: path.clone(),
            source,
        })?;
        let options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(1 << 30);
        Ok(Self {
            file,
            bytes_read: 0,
            path,
            reader: LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            end: ReadEnd::NotYet,
        })
    }

    /// How the read ended (after the iterator returned `None`).
    pub fn end(&self) -> &ReadEnd {
        &self.end
    }

    /// Bytes read from the file so far (for progress).
    pub fn bytes_read(&self) -> u64 {
        self.bytes_read
    }

    /// The channels seen so far, by id.
    pub fn channels(&self) -> impl Iterator<Item = &Arc<Channel>> {
        self.channels.values()
    }

    fn next_message(&mut self) -> Result<Option<Recorded>, RecordError> {
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.end = ReadEnd::Complete;
                    return Ok(None);
                }
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    self.end = ReadEnd::Truncated;
                    return Ok(None);
                }
                Some(Err(e)) => {
                    return Err(RecordError::Mcap {
                        path: self.path.clone(),
                        what: "invalid MCAP data",
                        reason: e.to_string(),
                    })
                }
                Some(Ok(ev)) => ev,
            };
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    let buf = self.reader.insert(n);
                    let read = self.file.read(buf).map_err(|source| RecordError::Io {
                        path: self.path.clone(),
                        source,
                    })?;
                    self.reader.notify_read(read);
                    self.bytes_read += read as u64;
                }
                LinearReadEvent::Record { data, opcode } => {
                    let record =
                        mcap::parse_record(opcode, data).map_err(|e| RecordError::Mcap {
                            path: self.path.clone(),
                            what: "invalid record",
                            reason: e.to_string(),
                        })?;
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
                            let schema = self.schemas.get(&c.schema_id).cloned();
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
                                return Err(RecordError::UnknownChannel {
                                    path: self.path.clone(),
                                    channel: header.channel_id,
                                    sequence: header.sequence,
                                });
                            };
                            return Ok(Some(Recorded {
                                channel: channel.clone(),
                                sequence: header.sequence,
                                log_time_ns: header.log_time,
                                publish_time_ns: header.publish_time,
                                data: data.into_owned(),
                            }));
                        }
                        _ => {}
                    }
                }
            }
        }
    }
}

impl Iterator for Reader {
    type Item = Result<Recorded, RecordError>;
    fn next(&mut self) -> Option<Self::Item> {
        if self.end != ReadEnd::NotYet {
            return None;
        }
        match self.next_message() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => None,
            Err(e) => {
                self.end = ReadEnd::Complete;
                Some(Err(e))
            }
        }
    }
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

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("agvloc-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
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
        let path = tmp("order.mcap");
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
        let path = tmp("cut.mcap");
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
        for cut in (0..full.len()).step_by(97) {
            let cut_path = tmp(&format!("cut-{cut}.mcap"));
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
            assert_eq!(r.end(), &ReadEnd::Truncated, "cut at {cut}");
            seen_partial |= n > 0 && n < 100;
            std::fs::remove_file(&cut_path).unwrap();
        }
        assert!(seen_partial);
    }

    #[test]
    fn replay_drives_the_replay_clock_and_paces_by_log_time() {
        let path = tmp("pace.mcap");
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
    fn garbage_is_an_error_naming_the_file() {
        let path = tmp("garbage.mcap");
        std::fs::write(&path, b"this is not an mcap file at all").unwrap();
        let mut r = Reader::open(&path).unwrap();
        let e = r.next().unwrap().unwrap_err();
        assert!(e.to_string().contains("garbage.mcap"), "{e}");
        assert!(r.next().is_none());
        let missing = Reader::open(tmp("missing.mcap")).err().unwrap();
        assert!(missing.to_string().contains("missing.mcap"));
    }
}

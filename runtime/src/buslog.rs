//! The nodes' log lines on the bus (`log`, docs/deployment.md "Logs"): a `tracing` layer that
//! queues every line of level info and above, and a forwarder thread that publishes them, so
//! that the black box records them and `agvloc view` and `agvloc bus echo log` show them
//! beside the data they are about. The journal keeps its own copy (the `fmt` layer).
//!
//! A line's node is the `node` field of the event when it has one (the supervisor names the
//! node it speaks of), else the thread's: a thread named `node-NAME` (the supervisor's thread
//! of node NAME) or `node-NAME.helper` (a node's own helper thread) is node NAME; every other
//! thread is the process's node (`supervisor` in `agvloc run`, NAME in a `--node NAME`
//! process).
//!
//! Logging never waits for the bus: the queue is bounded ([`QUEUE_LINES`]), a line that finds
//! it full is counted, and the next line published says how many were lost before it
//! (`dropped_before`).

use agvloc_bus::clock::Clock;
use agvloc_bus::payload::{
    floor_char_boundary, name_field, LogHeader, MsgHeader, LOG_DEBUG, LOG_ERROR, LOG_INFO,
    LOG_TEXT_BYTES, LOG_WARN,
};
use agvloc_bus::topic::LogTopic;
use agvloc_bus::{ipc, Bus, SlicePublisher};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::layer::Context;
use tracing_subscriber::Layer;

/// Lines that may wait for the forwarder.
pub const QUEUE_LINES: usize = 1024;

/// Lines kept from before the forwarder starts (configuration warnings): the first it sends.
pub const EARLY_LINES: usize = 256;

/// The forwarder's thread (its own lines are never forwarded: they would feed themselves).
pub const FORWARDER_THREAD: &str = "log-forwarder";

/// One line, as logged.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogLine {
    /// When it was logged, host monotonic ns.
    pub t_ns: u64,
    /// `LOG_*`.
    pub level: u32,
    /// The node it is of ("" for the process's node).
    pub node: String,
    /// `target: message field=value …`, at most [`LOG_TEXT_BYTES`].
    pub text: String,
    /// Lines lost just before this one (filled in when it is queued).
    pub dropped_before: u32,
}

#[derive(Debug)]
enum SinkState {
    /// No forwarder yet: lines wait here (at most [`EARLY_LINES`]).
    Early(Vec<LogLine>),
    /// A forwarder takes them.
    Attached(SyncSender<LogLine>),
    /// The forwarder has stopped: lines go to the journal only.
    Closed,
}

/// Where the layer puts lines: kept until a forwarder is attached, then queued for it.
#[derive(Debug)]
pub struct LogSink {
    state: Mutex<SinkState>,
    dropped: AtomicU32,
}

impl LogSink {
    /// A sink with no forwarder yet.
    pub const fn new() -> Self {
        Self {
            state: Mutex::new(SinkState::Early(Vec::new())),
            dropped: AtomicU32::new(0),
        }
    }

    fn state(&self) -> std::sync::MutexGuard<'_, SinkState> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues `line` with the count of lines lost before it; counts it as lost when the
    /// queue is full. Never waits.
    pub fn push(&self, mut line: LogLine) {
        let mut state = self.state();
        line.dropped_before = self.take_dropped();
        let lost = match &mut *state {
            SinkState::Early(lines) if lines.len() < EARLY_LINES => {
                lines.push(line);
                return;
            }
            SinkState::Early(_) => line.dropped_before,
            SinkState::Attached(tx) => match tx.try_send(line) {
                Ok(()) => return,
                Err(TrySendError::Full(l) | TrySendError::Disconnected(l)) => l.dropped_before,
            },
            SinkState::Closed => return,
        };
        self.lost(lost.saturating_add(1));
    }

    fn lost(&self, n: u32) {
        let _ = self
            .dropped
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |d| {
                Some(d.saturating_add(n))
            });
    }

    /// Attaches a queue of `capacity` lines (the early lines first) and returns its other end;
    /// `None` when a forwarder is attached already (a sink has one).
    pub fn attach(&self, capacity: usize) -> Option<Receiver<LogLine>> {
        let (tx, rx) = sync_channel(capacity.max(1));
        let mut state = self.state();
        if matches!(*state, SinkState::Attached(_)) {
            return None;
        }
        if let SinkState::Early(lines) = &mut *state {
            for line in lines.drain(..) {
                if let Err(TrySendError::Full(l) | TrySendError::Disconnected(l)) =
                    tx.try_send(line)
                {
                    self.lost(l.dropped_before.saturating_add(1));
                }
            }
        }
        *state = SinkState::Attached(tx);
        Some(rx)
    }

    /// Detaches the queue: lines go to the journal only from now on.
    pub fn detach(&self) {
        *self.state() = SinkState::Closed;
    }

    /// Lines lost since the last call.
    pub fn take_dropped(&self) -> u32 {
        self.dropped.swap(0, Ordering::Relaxed)
    }
}

impl Default for LogSink {
    fn default() -> Self {
        Self::new()
    }
}

/// The process's sink, which `agvloc run` forwards to the bus.
pub static LOG_SINK: LogSink = LogSink::new();

/// The `tracing` layer that puts lines into a [`LogSink`] (give it a level filter: the bus
/// carries info and above).
pub struct BusLogLayer {
    sink: &'static LogSink,
    clock: Arc<dyn Clock>,
}

impl BusLogLayer {
    /// Lines into `sink`, stamped by `clock`.
    pub fn new(sink: &'static LogSink, clock: Arc<dyn Clock>) -> Self {
        Self { sink, clock }
    }
}

/// The bus level of a `tracing` level.
pub fn level_of(level: &Level) -> u32 {
    match *level {
        Level::ERROR => LOG_ERROR,
        Level::WARN => LOG_WARN,
        Level::INFO => LOG_INFO,
        _ => LOG_DEBUG,
    }
}

/// The node a thread's name says (module docs), or `None` for the process's own.
pub fn node_of_thread(thread: Option<&str>) -> Option<&str> {
    let rest = thread?.strip_prefix("node-")?;
    let name = rest.split('.').next().unwrap_or(rest);
    (!name.is_empty()).then_some(name)
}

/// `s` with control characters escaped (as the journal's writer does: a line is one line, and
/// no escape sequence reaches a terminal), cut to at most `max` bytes at a character
/// boundary and marked with `…` when cut.
pub fn clean(s: &str, max: usize) -> String {
    let mut out = String::with_capacity(s.len().min(max));
    for c in s.chars() {
        if c.is_control() && c != '\t' {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
        if out.len() > max {
            break;
        }
    }
    if out.len() > max {
        let keep = floor_char_boundary(&out, max.saturating_sub('…'.len_utf8()));
        out.truncate(keep);
        out.push('…');
    }
    out
}

#[derive(Default)]
struct Fields {
    message: String,
    rest: String,
    node: Option<String>,
}

impl Fields {
    fn field(&mut self, name: &str, value: std::fmt::Arguments<'_>) {
        // The `log` crate's records (through tracing-log) carry their origin as `log.*`
        // fields; the journal's writer leaves them out too.
        if name.starts_with("log.") {
            return;
        }
        let _ = write!(self.rest, " {name}={value}");
    }
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "node" => self.node = Some(value.to_owned()),
            "message" => self.message.push_str(value),
            name => self.field(name, format_args!("{value:?}")),
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        match field.name() {
            "node" => {
                let v = format!("{value:?}");
                let unquoted = v
                    .strip_prefix('"')
                    .and_then(|x| x.strip_suffix('"'))
                    .map(str::to_owned);
                self.node = Some(unquoted.unwrap_or(v));
            }
            "message" => {
                let _ = write!(self.message, "{value:?}");
            }
            name => self.field(name, format_args!("{value:?}")),
        }
    }
}

impl<S: Subscriber> Layer<S> for BusLogLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        use tracing_log::NormalizeEvent;
        let thread = std::thread::current();
        if thread.name() == Some(FORWARDER_THREAD) {
            return;
        }
        // A `log` record's own target and level, not tracing-log's.
        let normalized = event.normalized_metadata();
        let meta = normalized.as_ref().unwrap_or_else(|| event.metadata());
        let mut f = Fields::default();
        event.record(&mut f);
        let node = f
            .node
            .or_else(|| node_of_thread(thread.name()).map(str::to_owned))
            .unwrap_or_default();
        let body = if f.message.is_empty() {
            f.rest.trim_start().to_owned()
        } else {
            f.message + &f.rest
        };
        self.sink.push(LogLine {
            t_ns: self.clock.now_ns(),
            level: level_of(meta.level()),
            node,
            text: clean(&format!("{}: {body}", meta.target()), LOG_TEXT_BYTES),
            dropped_before: 0,
        });
    }
}

/// Publishes a sink's lines on `log` from a thread of its own until dropped.
pub struct LogForwarder {
    sink: &'static LogSink,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl LogForwarder {
    /// Joins `domain` and forwards `sink`'s lines; lines of no node are `default_node`'s.
    pub fn start(
        sink: &'static LogSink,
        domain: &str,
        default_node: &str,
        clock: Arc<dyn Clock>,
    ) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = sync_channel::<Result<(), String>>(1);
        let Some(rx) = sink.attach(QUEUE_LINES) else {
            anyhow::bail!("the nodes' log has a forwarder already");
        };
        let (domain, default, st) = (domain.to_owned(), default_node.to_owned(), stop.clone());
        let spawned = std::thread::Builder::new()
            .name(FORWARDER_THREAD.into())
            .spawn(move || {
                // The bus's ports stay on the thread that opened them.
                let opened = Bus::<ipc::Service>::open(&domain, &format!("{default}-log"), clock)
                    .and_then(|bus| {
                        let p = bus.slice_publisher::<LogTopic>(LOG_TEXT_BYTES)?;
                        Ok((bus, p))
                    });
                let (_bus, mut publisher) = match opened {
                    Ok(o) => {
                        let _ = ready_tx.send(Ok(()));
                        o
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let publish = |publisher: &mut SlicePublisher<ipc::Service, LogTopic>,
                               line: LogLine| {
                    let node = if line.node.is_empty() {
                        &default
                    } else {
                        &line.node
                    };
                    let header = LogHeader {
                        msg: MsgHeader {
                            seq: 0,
                            t_event_ns: line.t_ns,
                            t_publish_ns: 0,
                        },
                        level: line.level,
                        dropped_before: line.dropped_before,
                        node: name_field(node),
                    };
                    if publisher.publish(header, line.text.as_bytes()).is_err() {
                        sink.lost(header.dropped_before.saturating_add(1));
                    }
                };
                loop {
                    match rx.recv_timeout(Duration::from_millis(100)) {
                        Ok(line) => publish(&mut publisher, line),
                        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                            // A reader that joined since gets the last lines (the history).
                            let _ = publisher.update_connections();
                        }
                        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                    }
                    if st.load(Ordering::SeqCst) {
                        // What was logged before the stop still goes out.
                        while let Ok(line) = rx.try_recv() {
                            publish(&mut publisher, line);
                        }
                        break;
                    }
                }
            });
        let thread = match spawned {
            Ok(t) => t,
            Err(e) => {
                sink.detach();
                return Err(e.into());
            }
        };
        let opened = ready_rx
            .recv()
            .map_err(|_| "the log forwarder ended before it started".to_owned())
            .and_then(|r| r);
        if let Err(e) = opened {
            sink.detach();
            let _ = thread.join();
            anyhow::bail!("the nodes' log cannot be published on the bus: {e}");
        }
        Ok(Self {
            sink,
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for LogForwarder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.sink.detach();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_bus::clock::ManualClock;
    use agvloc_bus::payload::log_level_name;
    use tracing_subscriber::layer::SubscriberExt;

    fn sink() -> &'static LogSink {
        Box::leak(Box::new(LogSink::new()))
    }

    fn with_layer(sink: &'static LogSink, f: impl FnOnce()) {
        let layer = BusLogLayer::new(sink, Arc::new(ManualClock::new(7)))
            .with_filter(tracing_subscriber::filter::LevelFilter::INFO);
        let subscriber = tracing_subscriber::registry().with(layer);
        tracing::subscriber::with_default(subscriber, f);
    }

    #[test]
    fn a_forwarder_that_cannot_join_the_bus_says_why_and_lines_stay_in_the_journal() {
        let sink = sink();
        let e = LogForwarder::start(sink, "no such/domain", "x", Arc::new(ManualClock::new(0)))
            .err()
            .expect("an invalid domain is refused");
        assert!(e.to_string().contains("cannot be published"), "{e}");
        with_layer(sink, || tracing::error!("journal only"));
        assert_eq!(
            sink.take_dropped(),
            0,
            "nothing waits for a forwarder that is not there"
        );
        assert!(matches!(*sink.state(), SinkState::Closed));
    }

    #[test]
    fn thread_names_say_the_node() {
        assert_eq!(node_of_thread(Some("node-plc")), Some("plc"));
        assert_eq!(node_of_thread(Some("node-gateway.modbus")), Some("gateway"));
        assert_eq!(node_of_thread(Some("main")), None);
        assert_eq!(node_of_thread(Some("node-")), None);
        assert_eq!(node_of_thread(None), None);
    }

    #[test]
    fn long_lines_are_cut_at_a_character_boundary_and_controls_escaped() {
        let s = clean(&"ä".repeat(600), LOG_TEXT_BYTES);
        assert!(s.len() <= LOG_TEXT_BYTES && s.ends_with('…'), "{}", s.len());
        assert_eq!(clean("short", 10), "short");
        assert_eq!(clean("a\nb\u{1b}[31m\tc", 100), "a\\nb\\u{1b}[31m\tc");
        let s = clean(&"\n".repeat(2000), LOG_TEXT_BYTES);
        assert!(
            s.len() <= LOG_TEXT_BYTES && s.starts_with("\\n\\n"),
            "{}",
            s.len()
        );
    }

    #[test]
    fn lines_before_the_forwarder_are_kept_and_go_first() {
        let sink = sink();
        with_layer(sink, || {
            for k in 0..EARLY_LINES + 3 {
                tracing::warn!(k, "early");
            }
        });
        let rx = sink.attach(QUEUE_LINES).unwrap();
        with_layer(sink, || tracing::warn!("late"));
        let got: Vec<LogLine> = rx.try_iter().collect();
        assert_eq!(got.len(), EARLY_LINES + 1);
        assert!(got[0].text.ends_with("early k=0"), "{}", got[0].text);
        let late = got.last().unwrap();
        assert!(late.text.ends_with("late"), "{}", late.text);
        assert_eq!(
            late.dropped_before, 3,
            "the 3 beyond the early lines are counted"
        );
        sink.detach();
        with_layer(sink, || tracing::warn!("after the stop"));
        assert!(rx.try_recv().is_err(), "a stopped sink queues nothing");
    }

    #[test]
    fn log_crate_records_read_as_the_journal_shows_them() {
        let sink = sink();
        let rx = sink.attach(8).unwrap();
        with_layer(sink, || {
            let record = log::Record::builder()
                .args(format_args!("connection reset"))
                .level(log::Level::Warn)
                .target("tokio_modbus::server")
                .module_path(Some("tokio_modbus::server::tcp"))
                .file(Some("/x/server.rs"))
                .line(Some(9))
                .build();
            tracing_log::format_trace(&record).unwrap();
            tracing::info!(count = 3);
        });
        let a = rx.try_recv().unwrap();
        assert_eq!(a.level, LOG_WARN);
        assert_eq!(a.text, "tokio_modbus::server: connection reset");
        let b = rx.try_recv().unwrap();
        assert_eq!(b.text, "agvloc_runtime::buslog::tests: count=3");
    }

    #[test]
    fn lines_carry_level_node_fields_and_time_and_debug_is_left_out() {
        let sink = sink();
        let rx = sink.attach(8).unwrap();
        with_layer(sink, || {
            tracing::debug!("not on the bus");
            tracing::warn!(port = 5000, "PLC silent");
            tracing::error!(node = "camera", reason = %"no frame", "node failed");
        });
        let mut got = std::iter::from_fn(|| rx.try_recv().ok());
        let a = got.next().unwrap();
        assert_eq!(
            a,
            LogLine {
                t_ns: 7,
                level: LOG_WARN,
                node: String::new(),
                text: "agvloc_runtime::buslog::tests: PLC silent port=5000".into(),
                dropped_before: 0,
            }
        );
        let b = got.next().unwrap();
        assert_eq!((b.level, b.node.as_str()), (LOG_ERROR, "camera"));
        assert_eq!(
            b.text,
            "agvloc_runtime::buslog::tests: node failed reason=no frame"
        );
        assert!(got.next().is_none(), "debug stays off the bus");
    }

    #[test]
    fn a_full_queue_counts_what_it_loses_and_no_line_waits() {
        let sink = sink();
        let rx = sink.attach(2).unwrap();
        with_layer(sink, || {
            for k in 0..5 {
                tracing::info!(k, "line");
            }
        });
        assert_eq!(rx.try_iter().count(), 2);
        assert_eq!(sink.take_dropped(), 3);
        assert_eq!(sink.take_dropped(), 0);
        // The next line that finds room says how many went before it.
        sink.lost(3);
        with_layer(sink, || tracing::info!("room again"));
        assert_eq!(rx.try_recv().unwrap().dropped_before, 3);
    }

    #[test]
    fn the_forwarder_publishes_each_line_with_its_node_and_what_was_lost() {
        let domain = format!("t{}_buslog", std::process::id());
        let sink = sink();
        let clock: Arc<dyn Clock> = Arc::new(ManualClock::new(100));
        let bus = Bus::<ipc::Service>::open(&domain, "reader", clock.clone()).unwrap();
        let sub = bus.slice_subscriber::<LogTopic>().unwrap();
        sink.lost(4);
        let fwd = LogForwarder::start(sink, &domain, "supervisor", clock.clone()).unwrap();
        let layer = BusLogLayer::new(sink, clock)
            .with_filter(tracing_subscriber::filter::LevelFilter::INFO);
        let subscriber = tracing_subscriber::registry().with(layer);
        tracing::subscriber::with_default(subscriber, || tracing::warn!("from the main thread"));
        // A node's thread (the daemon's subscriber is global; a test's is per thread).
        let sub2 = tracing_subscriber::registry().with(
            BusLogLayer::new(sink, Arc::new(ManualClock::new(200)))
                .with_filter(tracing_subscriber::filter::LevelFilter::INFO),
        );
        let d = tracing::Dispatch::new(sub2);
        std::thread::Builder::new()
            .name("node-imu".into())
            .spawn(move || {
                tracing::dispatcher::with_default(&d, || tracing::info!("IMU reconnected"));
            })
            .unwrap()
            .join()
            .unwrap();
        let mut lines = Vec::new();
        for _ in 0..1000 {
            while let Some(m) = sub.receive().unwrap() {
                lines.push((*m.header(), String::from_utf8(m.bytes().to_vec()).unwrap()));
            }
            if lines.len() >= 2 {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        // A second forwarder on the same sink is refused and takes nothing from the first.
        assert!(
            LogForwarder::start(sink, &domain, "other", Arc::new(ManualClock::new(0))).is_err()
        );
        // A reader that joins later (the black box starting, a view) gets the last lines.
        let late = bus.slice_subscriber::<LogTopic>().unwrap();
        let mut history = 0;
        for _ in 0..1000 {
            while late.receive().unwrap().is_some() {
                history += 1;
            }
            if history >= 2 {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(history, 2, "the history holds both lines");
        drop(fwd);
        assert_eq!(lines.len(), 2, "{lines:?}");
        let (h0, t0) = &lines[0];
        assert_eq!(h0.node_name(), "supervisor");
        assert_eq!(log_level_name(h0.level), Some("warn"));
        assert_eq!(h0.dropped_before, 4);
        assert_eq!(h0.msg.t_event_ns, 100);
        assert!(t0.ends_with(": from the main thread"), "{t0}");
        let (h1, t1) = &lines[1];
        assert_eq!(h1.node_name(), "imu");
        assert_eq!((h1.level, h1.dropped_before, h1.msg.seq), (LOG_INFO, 0, 1));
        assert_eq!(h1.msg.t_event_ns, 200);
        assert!(t1.ends_with(": IMU reconnected"), "{t1}");
    }
}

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
use agvloc_bus::{ipc, Bus};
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
}

/// Where the layer puts lines: nowhere until a forwarder is attached.
#[derive(Debug)]
pub struct LogSink {
    tx: Mutex<Option<SyncSender<LogLine>>>,
    dropped: AtomicU32,
}

impl LogSink {
    /// A sink with no forwarder.
    pub const fn new() -> Self {
        Self {
            tx: Mutex::new(None),
            dropped: AtomicU32::new(0),
        }
    }

    fn sender(&self) -> std::sync::MutexGuard<'_, Option<SyncSender<LogLine>>> {
        self.tx.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues `line`; counts it as lost when the queue is full.
    pub fn push(&self, line: LogLine) {
        let full = match self.sender().as_ref() {
            None => return,
            Some(tx) => matches!(tx.try_send(line), Err(TrySendError::Full(_))),
        };
        if full {
            self.lost(1);
        }
    }

    fn lost(&self, n: u32) {
        let _ = self
            .dropped
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |d| {
                Some(d.saturating_add(n))
            });
    }

    /// Attaches a queue of `capacity` lines and returns its other end.
    pub fn attach(&self, capacity: usize) -> Receiver<LogLine> {
        let (tx, rx) = sync_channel(capacity);
        *self.sender() = Some(tx);
        rx
    }

    /// Detaches the queue: lines go nowhere again.
    pub fn detach(&self) {
        *self.sender() = None;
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

/// `s` cut to at most `max` bytes at a character boundary, marked with `…` when cut.
pub fn cut(mut s: String, max: usize) -> String {
    if s.len() > max {
        let keep = floor_char_boundary(&s, max.saturating_sub('…'.len_utf8()));
        s.truncate(keep);
        s.push('…');
    }
    s
}

#[derive(Default)]
struct Fields {
    message: String,
    rest: String,
    node: Option<String>,
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "node" => self.node = Some(value.to_owned()),
            "message" => self.message.push_str(value),
            name => {
                let _ = write!(self.rest, " {name}={value:?}");
            }
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        match field.name() {
            "node" => self.node = Some(format!("{value:?}")),
            "message" => {
                let _ = write!(self.message, "{value:?}");
            }
            name => {
                let _ = write!(self.rest, " {name}={value:?}");
            }
        }
    }
}

impl<S: Subscriber> Layer<S> for BusLogLayer {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let thread = std::thread::current();
        if thread.name() == Some(FORWARDER_THREAD) {
            return;
        }
        let meta = event.metadata();
        let mut f = Fields::default();
        event.record(&mut f);
        let node = f
            .node
            .or_else(|| node_of_thread(thread.name()).map(str::to_owned))
            .unwrap_or_default();
        let text = cut(
            format!("{}: {}{}", meta.target(), f.message, f.rest),
            LOG_TEXT_BYTES,
        );
        self.sink.push(LogLine {
            t_ns: self.clock.now_ns(),
            level: level_of(meta.level()),
            node,
            text,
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
        let rx = sink.attach(QUEUE_LINES);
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
                let mut publish = |line: LogLine| {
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
                        dropped_before: sink.take_dropped(),
                        node: name_field(node),
                    };
                    if publisher.publish(header, line.text.as_bytes()).is_err() {
                        sink.lost(header.dropped_before.saturating_add(1));
                    }
                };
                loop {
                    match rx.recv_timeout(Duration::from_millis(100)) {
                        Ok(line) => publish(line),
                        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                    }
                    if st.load(Ordering::SeqCst) {
                        // What was logged before the stop still goes out.
                        while let Ok(line) = rx.try_recv() {
                            publish(line);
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
    fn thread_names_say_the_node() {
        assert_eq!(node_of_thread(Some("node-plc")), Some("plc"));
        assert_eq!(node_of_thread(Some("node-gateway.modbus")), Some("gateway"));
        assert_eq!(node_of_thread(Some("main")), None);
        assert_eq!(node_of_thread(Some("node-")), None);
        assert_eq!(node_of_thread(None), None);
    }

    #[test]
    fn long_lines_are_cut_at_a_character_boundary() {
        let s = cut("ä".repeat(600), LOG_TEXT_BYTES);
        assert!(s.len() <= LOG_TEXT_BYTES && s.ends_with('…'), "{}", s.len());
        assert_eq!(cut("short".into(), 10), "short");
    }

    #[test]
    fn lines_carry_level_node_fields_and_time_and_debug_is_left_out() {
        let sink = sink();
        let rx = sink.attach(8);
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
        let rx = sink.attach(2);
        with_layer(sink, || {
            for k in 0..5 {
                tracing::info!(k, "line");
            }
        });
        assert_eq!(rx.try_iter().count(), 2);
        assert_eq!(sink.take_dropped(), 3);
        assert_eq!(sink.take_dropped(), 0);
        sink.detach();
        with_layer(sink, || tracing::warn!("nowhere"));
        assert_eq!(sink.take_dropped(), 0, "without a queue nothing is lost");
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
        // Once stopped, lines go nowhere (and are not counted as lost).
        tracing::subscriber::with_default(
            tracing_subscriber::registry()
                .with(BusLogLayer::new(sink, Arc::new(ManualClock::new(1)))),
            || tracing::error!("after the stop"),
        );
        assert_eq!(sink.take_dropped(), 0);
    }
}

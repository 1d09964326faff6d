//! `agvloc bus list | echo | hz`.

use super::{live_bus, print_json, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::dynamic::{self, AnySubscriber};
use agvloc_bus::{ipc, Bus};
use serde_json::json;
use std::time::Duration;

/// Look at the live bus.
#[derive(Debug, clap::Subcommand)]
pub enum BusCommand {
    /// List the topics that exist in the domain, with the processes attached to each.
    List {
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the messages of a topic as they arrive (frames: header and pixel summary).
    Echo {
        /// The topic, e.g. fusion/pose (`agvloc bus list` shows them).
        topic: String,
        /// Stop after this many messages.
        #[arg(long)]
        count: Option<u64>,
        /// Print one JSON object with all messages at the end (needs --count, or stop with
        /// Ctrl-C).
        #[arg(long, conflicts_with = "jsonl")]
        json: bool,
        /// Print each message as one JSON line as it arrives.
        #[arg(long)]
        jsonl: bool,
    },
    /// Measure the message rate of a topic.
    Hz {
        /// The topic.
        topic: String,
        /// Measure over this many seconds.
        #[arg(value_parser = super::args::positive_f64, long, default_value_t = 5.0)]
        duration_s: f64,
        /// Or stop after this many messages.
        #[arg(long)]
        count: Option<u64>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a `bus` subcommand.
pub fn run(global: &Global, cmd: BusCommand) -> anyhow::Result<()> {
    match cmd {
        BusCommand::List { json } => list(global, json),
        BusCommand::Echo {
            topic,
            count,
            json,
            jsonl,
        } => echo(global, &topic, count, json, jsonl),
        BusCommand::Hz {
            topic,
            duration_s,
            count,
            json,
        } => hz(global, &topic, duration_s, count, json),
    }
}

fn list(global: &Global, json: bool) -> anyhow::Result<()> {
    // Processes that died (kill -9) leave their ports behind until a node cleans them up:
    // clean up first, so that only live topics are listed.
    live_bus(global, "lister")?.cleanup_dead_nodes();
    let topics = Bus::<ipc::Service>::list(&global.domain)?;
    if json {
        return print_json(&json!({"domain": global.domain, "topics": topics}));
    }
    if topics.is_empty() {
        outln!("no topics in domain {:?}", global.domain);
    }
    for t in topics {
        outln!("{:<16} {:<22} {} node(s)", t.name, t.payload_type, t.nodes);
    }
    Ok(())
}

/// Polls `sub` until `stop` says so or a signal arrives; `each` gets every message.
fn poll(
    bus: &Bus<ipc::Service>,
    sub: &mut dyn AnySubscriber,
    mut each: impl FnMut(dynamic::WireMessage) -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
    loop {
        while let Some(m) = sub.receive()? {
            if !each(m)? {
                return Ok(());
            }
        }
        bus.wait(Duration::from_millis(1));
        if super::stop_requested() {
            return Ok(()); // Ctrl-C: finish what was asked cleanly.
        }
    }
}

fn echo(
    global: &Global,
    topic: &str,
    count: Option<u64>,
    json: bool,
    jsonl: bool,
) -> anyhow::Result<()> {
    let topic = dynamic::topic_name(topic)?;
    let bus = live_bus(global, "echo")?;
    let mut sub = dynamic::subscriber(&bus, topic)?;
    let mut all = Vec::new();
    let mut n = 0u64;
    poll(&bus, sub.as_mut(), |m| {
        let value = dynamic::to_json(topic, &m.bytes)?;
        if json {
            all.push(value);
        } else if jsonl {
            outln!("{}", serde_json::to_string(&value)?);
        } else {
            outln!("{topic} {}", serde_json::to_string_pretty(&value)?);
        }
        n += 1;
        Ok(count.is_none_or(|c| n < c))
    })?;
    if json {
        print_json(&json!({"topic": topic, "messages": all}))?;
    }
    Ok(())
}

/// Rate statistics of a message stream.
#[derive(Debug, Default)]
struct RateStats {
    last_rx_ns: Option<u64>,
    periods_ns: Vec<f64>,
    event_periods_ns: Vec<f64>,
    gaps: u64,
    /// Per publisher's stream (`vision/pose`: per camera, each vision publishes its own
    /// sequence and its own exposures), the last sequence number and event time.
    last: std::collections::BTreeMap<u32, (u64, u64)>,
}

impl RateStats {
    fn add(&mut self, rx_ns: u64, header: &agvloc_bus::payload::MsgHeader, stream: u32) {
        if let Some(last) = self.last_rx_ns {
            self.periods_ns.push(rx_ns.saturating_sub(last) as f64);
        }
        self.last_rx_ns = Some(rx_ns);
        if let Some((s, e)) = self.last.insert(stream, (header.seq, header.t_event_ns)) {
            self.event_periods_ns
                .push(header.t_event_ns as f64 - e as f64);
            if header.seq != s.wrapping_add(1) {
                self.gaps += 1;
            }
        }
    }
}

/// The publisher's stream a message is of: its camera for `vision/pose` (one vision node per
/// camera chain, each with its own sequence), 0 for every other topic.
fn stream_of(topic: &str, bytes: &[u8]) -> u32 {
    use agvloc_bus::topic::{Topic, VisionPoseTopic};
    if topic == VisionPoseTopic::NAME {
        dynamic::decode::<VisionPoseTopic>(bytes).map_or(0, |(_, p)| p.camera_id)
    } else {
        0
    }
}

fn summary(periods_ns: &[f64]) -> serde_json::Value {
    if periods_ns.is_empty() {
        return json!(null);
    }
    let n = periods_ns.len() as f64;
    let mean = periods_ns.iter().sum::<f64>() / n;
    let var = periods_ns.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / n;
    let min = periods_ns.iter().copied().fold(f64::INFINITY, f64::min);
    let max = periods_ns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    json!({
        "rate_hz": if mean > 0.0 { 1e9 / mean } else { 0.0 },
        "period_ms": {"mean": mean * 1e-6, "std": var.sqrt() * 1e-6, "min": min * 1e-6, "max": max * 1e-6},
    })
}

fn hz(
    global: &Global,
    topic: &str,
    duration_s: f64,
    count: Option<u64>,
    json: bool,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        duration_s.is_finite() && duration_s > 0.0,
        "--duration-s must be a positive number of seconds, not {duration_s}"
    );
    let topic = dynamic::topic_name(topic)?;
    let bus = live_bus(global, "hz")?;
    let mut sub = dynamic::subscriber(&bus, topic)?;
    let clock = MonotonicClock;
    let start = clock.now_ns();
    let end = start.saturating_add((duration_s * 1e9) as u64);
    let mut stats = RateStats::default();
    let mut n = 0u64;
    let mut last_report = start;
    loop {
        while let Some(m) = sub.receive()? {
            stats.add(clock.now_ns(), &m.header, stream_of(topic, &m.bytes));
            n += 1;
            if count.is_some_and(|c| n >= c) {
                break;
            }
        }
        bus.wait(Duration::from_millis(1));
        let now = clock.now_ns();
        if !json && now - last_report >= 1_000_000_000 {
            last_report = now;
            let s = summary(&stats.periods_ns);
            eprintln!("{topic}: {n} messages, {}", s["rate_hz"]);
        }
        if now >= end || count.is_some_and(|c| n >= c) || super::stop_requested() {
            break;
        }
    }
    let out = json!({
        "topic": topic,
        "messages": n,
        "sequence_gaps": if agvloc_bus::topic::sequence_per_publisher(topic) { serde_json::Value::Null } else { json!(stats.gaps) },
        "received": summary(&stats.periods_ns),
        "event_time": summary(&stats.event_periods_ns),
    });
    if json {
        print_json(&out)
    } else {
        outln!("{}", serde_json::to_string_pretty(&out)?);
        Ok(())
    }
}

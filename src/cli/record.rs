//! `agvloc record`, `agvloc replay`, `agvloc inspect`: MCAP recordings of the bus.

use super::{live_bus, print_json, Global};
use agvloc_bus::clock::{Clock, ManualClock, MonotonicClock};
use agvloc_bus::dynamic::{self, AnyPublisher};
use agvloc_bus::topic::all_topics;
use agvloc_bus::Delivery;
use agvloc_record::{
    bus_channel, Compression, ReadEnd, Reader, Recorder, RecorderOptions, Replayer,
};
use anyhow::Context;
use serde_json::json;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Record bus topics to an MCAP file until Ctrl-C, --duration-s or --count.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The file to write.
    #[arg(long)]
    out: PathBuf,
    /// Topics to record (default: every topic, raw device traffic included).
    topics: Vec<String>,
    /// Stop after this many seconds.
    #[arg(long, value_parser = super::args::positive_f64)]
    duration_s: Option<f64>,
    /// Stop after this many messages in all.
    #[arg(long)]
    count: Option<u64>,
    /// Chunk compression: zstd, lz4 or none.
    #[arg(long, default_value = "zstd")]
    compression: Compression,
    /// Print a JSON summary on stdout at the end.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc record`.
pub fn record(global: &Global, args: RecordArgs) -> anyhow::Result<()> {
    let topics: Vec<&'static str> = if args.topics.is_empty() {
        all_topics().collect()
    } else {
        args.topics
            .iter()
            .map(|t| dynamic::topic_name(t))
            .collect::<Result<_, _>>()?
    };
    let bus = live_bus(global, "recorder")?;
    let options = RecorderOptions {
        compression: args.compression,
        ..Default::default()
    };
    let mut rec = Recorder::create(&args.out, options)?;
    let mut taps = Vec::new();
    for &topic in &topics {
        let channel = rec.add_channel(&bus_channel(topic)?)?;
        taps.push((dynamic::subscriber(&bus, topic)?, channel));
    }
    let clock = MonotonicClock;
    let end_ns = args.duration_s.map(|d| {
        clock
            .now_ns()
            .saturating_add((d * 1e9).min(u64::MAX as f64) as u64)
    });
    let mut counts: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut total = 0u64;
    let mut last_cleanup_ns = clock.now_ns();
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_draw_target(if args.json {
        indicatif::ProgressDrawTarget::hidden()
    } else {
        indicatif::ProgressDrawTarget::stderr()
    });
    let mut stopping = false;
    'outer: loop {
        for (sub, channel) in &mut taps {
            while let Some(m) = sub.receive()? {
                // log time = when the message became available on the bus (its publish time);
                // the event time stays in the header inside the data.
                rec.write(
                    *channel,
                    m.header.t_publish_ns,
                    m.header.t_publish_ns,
                    m.bytes,
                )?;
                *counts.entry(m.topic).or_default() += 1;
                total += 1;
                if args.count.is_some_and(|c| total >= c) {
                    break 'outer;
                }
            }
        }
        if clock.now_ns() - last_cleanup_ns > 1_000_000_000 {
            last_cleanup_ns = clock.now_ns();
            bus.cleanup_dead_nodes(); // publishers that died leave nothing behind
        }
        // Quiet topics are on disk within the flush interval too (crash safety).
        rec.tick(clock.now_ns())?;
        spinner.set_message(format!("{total} messages → {}", args.out.display()));
        spinner.tick();
        if stopping {
            break; // the pass after the stop took what had come meanwhile
        }
        bus.wait(Duration::from_millis(1));
        stopping = end_ns.is_some_and(|e| clock.now_ns() >= e) || super::stop_requested();
    }
    spinner.finish_and_clear();
    let stats = rec.finish()?;
    let out = json!({
        "out": args.out, "messages": stats.messages, "late": stats.late,
        "message_bytes": stats.message_bytes, "topics": counts,
    });
    if args.json {
        print_json(&out)
    } else {
        eprintln!(
            "recorded {} messages ({} bytes) to {}",
            stats.messages,
            stats.message_bytes,
            args.out.display()
        );
        Ok(())
    }
}

/// Re-publish a recording on the bus with its original headers.
#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording.
    file: PathBuf,
    /// Speed relative to real time (2 = twice as fast); 0 = as fast as the slowest subscriber
    /// takes the messages (start the replay before its consumers, so that it creates the
    /// topics without overflow).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 1.0)]
    speed: f64,
    /// Replay only these topics (default: all in the file).
    #[arg(long = "topic")]
    topics: Vec<String>,
    /// Before each topic's first message, wait until it has a subscriber.
    #[arg(long)]
    wait_for_subscribers: bool,
    /// After the last message, keep the topics open until Ctrl-C: a subscriber can take a
    /// message only while its publisher lives. (A slow consumer does not lose messages while
    /// the replay runs: the replay creates its topics without overflow and waits for it; see
    /// docs/recording.md.)
    #[arg(long)]
    hold: bool,
    /// Print a JSON summary on stdout at the end.
    #[arg(long)]
    json: bool,
}

/// Runs `agvloc replay`.
pub fn replay(global: &Global, args: ReplayArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.speed.is_finite() && args.speed >= 0.0,
        "--speed must be 0 (as fast as possible) or a positive factor, not {}",
        args.speed
    );
    let only: Vec<&'static str> = args
        .topics
        .iter()
        .map(|t| dynamic::topic_name(t))
        .collect::<Result<_, _>>()?;
    let bus = live_bus(global, "replay")?;
    let size = std::fs::metadata(&args.file)
        .with_context(|| format!("{}", args.file.display()))?
        .len();
    let replay_clock = Arc::new(ManualClock::new(0));
    let mut replayer = Replayer::new(
        Reader::open(&args.file)?,
        args.speed,
        replay_clock,
        Arc::new(MonotonicClock),
    );
    // Every topic of the file is created before anything is published, without overflow
    // (unless a consumer created it first): a slow consumer then holds the replay up instead of
    // losing messages. The channels are declared at the start of agvloc's recordings.
    let mut publishers: HashMap<String, Box<dyn AnyPublisher>> = HashMap::new();
    {
        let mut scan = Reader::open(&args.file)?;
        let _ = scan.next();
        let mut declared: Vec<_> = scan.channels().cloned().collect();
        declared.sort_by(|a, b| a.topic.cmp(&b.topic));
        for c in declared {
            let Ok(name) = dynamic::topic_name(&c.topic) else {
                continue;
            };
            check_schema(&args.file, &c, name)?;
            if only.is_empty() || only.contains(&name) {
                let p = dynamic::publisher(&bus, name, None, Delivery::Lossless)?;
                publishers.insert(name.to_owned(), p);
            }
        }
    }
    let lossy: Vec<&str> = publishers
        .iter()
        .filter(|(_, p)| p.overflows())
        .map(|(t, _)| t.as_str())
        .collect();
    if !lossy.is_empty() {
        eprintln!(
            "warning: {} already existed with overflow (a consumer started first): a slow \
             consumer of them loses messages; start the replay before its consumers",
            lossy.join(", ")
        );
    }
    let lossy: Vec<String> = lossy.into_iter().map(str::to_owned).collect();
    let bar = super::bytes_bar(size, args.json);
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    // Topics whose first message has gone (only before it does the replay wait for a
    // subscriber: a consumer that ends early must not hold the rest of the replay).
    let mut started = std::collections::HashSet::new();
    let mut skipped = 0u64;
    let (mut first_ns, mut last_ns) = (None, 0u64);
    let mut sleep = |d: Duration| {
        bus.wait(d);
        !super::stop_requested()
    };
    while let Some(m) = replayer.next_message(&mut sleep) {
        let m = m?;
        let topic = m.channel.topic.as_str();
        let Ok(name) = dynamic::topic_name(topic) else {
            skipped += 1; // a channel that is not a bus topic (foreign data in the file)
            continue;
        };
        check_schema(&args.file, &m.channel, name)?;
        if !only.is_empty() && !only.contains(&name) {
            continue;
        }
        let publisher = match publishers.entry(name.to_owned()) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert(dynamic::publisher(&bus, name, None, Delivery::Lossless)?)
            }
        };
        if args.wait_for_subscribers && started.insert(name) {
            while publisher.subscribers() == 0 {
                bus.wait(Duration::from_millis(5));
                anyhow::ensure!(
                    !super::stop_requested(),
                    "stopped while waiting for a subscriber of {name}"
                );
            }
        }
        publisher.publish_wire(&m.data).with_context(|| {
            format!("{}: message {} of {topic}", args.file.display(), m.sequence)
        })?;
        first_ns = Some(first_ns.map_or(m.log_time_ns, |f: u64| f.min(m.log_time_ns)));
        last_ns = last_ns.max(m.log_time_ns);
        *counts.entry(name.to_owned()).or_default() += 1;
        if counts.values().sum::<u64>() % 1024 == 0 {
            // A consumer that died must not hold the replay for LOSSLESS_PATIENCE each time.
            bus.cleanup_dead_nodes();
        }
        bar.set_position(replayer.reader().bytes_read());
    }
    bar.finish_and_clear();
    let truncated = replayer.reader().end() == &ReadEnd::Truncated;
    let damage = replayer.reader().damage();
    if truncated {
        eprintln!(
            "warning: {} is cut short (a crash?); replayed up to its last complete chunk",
            args.file.display()
        );
    }
    if damage.any() {
        eprintln!(
            "warning: {} is damaged; skipped {} bad chunks, {} bad records, {} messages of lost channels",
            args.file.display(),
            damage.bad_chunks,
            damage.bad_records,
            damage.orphaned_messages
        );
    }
    let span_s = first_ns.map_or(0.0, |f| last_ns.saturating_sub(f) as f64 * 1e-9);
    let out = json!({
        "file": args.file, "messages": counts.values().sum::<u64>(), "topics": counts,
        "skipped": skipped, "span_s": span_s, "truncated": truncated, "damage": damage,
        "overflowing_topics": lossy,
    });
    if args.json {
        print_json(&out)?;
    } else {
        eprintln!(
            "replayed {} messages spanning {span_s:.3} s",
            out["messages"]
        );
    }
    if args.hold {
        // The publishers stay alive, serving late joiners, until Ctrl-C / SIGTERM.
        use std::io::Write;
        std::io::stdout().flush()?;
        while !super::stop_requested() {
            for p in publishers.values() {
                p.update_connections()?;
            }
            bus.wait(Duration::from_millis(10));
        }
    }
    Ok(())
}

/// Summarise a recording.
#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// The recording.
    file: PathBuf,
    /// Write a clean, indexed, finished copy of what can be read (after a crash, or from a
    /// damaged file) to this path; the original is left as it is.
    #[arg(long, value_name = "OUT.mcap")]
    recover: Option<PathBuf>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Refuses a channel whose schema is not its topic's: replaying it would publish bytes laid out
/// for another type.
fn check_schema(
    file: &std::path::Path,
    channel: &agvloc_record::Channel,
    topic: &'static str,
) -> anyhow::Result<()> {
    let want = dynamic::schema_name(topic)?;
    let have = channel.schema.as_ref().map(|s| s.name.as_str());
    anyhow::ensure!(
        have == Some(want) && channel.message_encoding == dynamic::WIRE_ENCODING,
        "{}: channel {topic} carries schema {:?} in encoding {:?}, but {topic} is {want:?} in {:?}",
        file.display(),
        have.unwrap_or("(none)"),
        channel.message_encoding,
        dynamic::WIRE_ENCODING
    );
    Ok(())
}

/// Runs `agvloc inspect`.
pub fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    #[derive(Default, serde::Serialize)]
    struct Tally {
        messages: u64,
        bytes: u64,
        first_log_ns: u64,
        last_log_ns: u64,
        schema: String,
        encoding: String,
    }
    if let Some(out) = &args.recover {
        anyhow::ensure!(
            out != &args.file,
            "--recover must name a new file, not the recording itself"
        );
        let r = agvloc_record::recover(&args.file, out)?;
        let j = json!({
            "file": args.file, "out": out, "messages": r.messages,
            "end": if r.was_complete { "complete" } else { "truncated" }, "damage": r.damage,
        });
        if args.json {
            return print_json(&j);
        }
        outln!(
            "{}: {} messages recovered to {} ({})",
            args.file.display(),
            r.messages,
            out.display(),
            if r.was_complete {
                "the original was complete"
            } else {
                "the original was cut short"
            }
        );
        return Ok(());
    }
    let mut reader = Reader::open(&args.file)?;
    let mut channels: BTreeMap<String, Tally> = BTreeMap::new();
    let mut messages = 0u64;
    for m in reader.by_ref() {
        let m = m?;
        messages += 1;
        let t = channels
            .entry(m.channel.topic.clone())
            .or_insert_with(|| Tally {
                first_log_ns: m.log_time_ns,
                last_log_ns: m.log_time_ns,
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default(),
                encoding: m.channel.message_encoding.clone(),
                ..Default::default()
            });
        t.messages += 1;
        t.bytes += m.data.len() as u64;
        t.first_log_ns = t.first_log_ns.min(m.log_time_ns);
        t.last_log_ns = t.last_log_ns.max(m.log_time_ns);
    }
    let end = match reader.end() {
        ReadEnd::Truncated => "truncated",
        _ => "complete",
    };
    let damage = reader.damage();
    let out = json!({
        "file": args.file, "end": end, "messages": messages, "damage": damage,
        "channels": channels,
    });
    if args.json {
        return print_json(&out);
    }
    outln!("{} ({end}, {messages} messages)", args.file.display());
    if damage.any() {
        outln!(
            "  damaged: {} bad chunks and {} bad records skipped ({} bytes), {} messages of lost channels",
            damage.bad_chunks, damage.bad_records, damage.skipped_bytes, damage.orphaned_messages
        );
    }
    if end == "truncated" {
        outln!(
            "  cut short: `agvloc inspect {} --recover OUT.mcap` writes a clean copy",
            args.file.display()
        );
    }
    for (topic, t) in &channels {
        let span = t.last_log_ns.saturating_sub(t.first_log_ns) as f64 * 1e-9;
        outln!(
            "  {topic:<16} {:>8} messages {:>12} bytes  {span:>9.3} s  {}",
            t.messages,
            t.bytes,
            t.schema
        );
    }
    Ok(())
}

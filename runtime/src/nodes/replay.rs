//! The replay node: what the device nodes published, re-published from a recording (the
//! black box, `agvloc record`) with its original headers and at its pace, so that the
//! processing nodes (vision, fusion, gateway) run on an incident again
//! (`agvloc run --config F --replay FILE`, docs/deployment.md). A folder is its recordings
//! (`*.mcap`, a black box's ring) one after the other, in the order of their names (the black
//! box names its segments by their start).
//!
//! The processing nodes start beside it (threads, or processes with `--split`): with
//! [`ReplayNode::for_consumers`] the replay plays its first message only once each of them
//! has reported on `health` itself, which it does only after it has subscribed to its
//! topics (or, if one never does, after [`CONSUMER_WAIT`], saying which), so that the start
//! of an incident is not played to nobody. Another subscriber (a live view, `bus echo`) does
//! not count. From then on its topics are lossless: a slow consumer slows the replay down
//! instead of losing messages.

use crate::supervisor::{ERROR_FINISHED, ERROR_IN_FAULT, ERROR_RESTARTING};
use crate::{Counters, Node, Step};
use agvloc_bus::clock::ManualClock;
use agvloc_bus::dynamic::{self, AnyPublisher};
use agvloc_bus::payload::HEALTH_FAULT;
use agvloc_bus::topic::HealthTopic;
use agvloc_bus::{ipc, Bus, Delivery, Subscriber};
use agvloc_record::{Reader, Replayer};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// The topics of the device nodes: what a replay re-publishes (the back camera chain's too).
/// The processing nodes' own outputs in the file (`vision/*`, `fusion/pose`) are left out:
/// the nodes make them anew.
pub const DEVICE_TOPICS: &[&str] = &[
    "camera/frame",
    "platform/state",
    "back/camera/frame",
    "back/platform/state",
    "imu/sample",
    "plc/wheels",
    "odometry/twist",
    "gateway/command",
];

/// How long the replay waits for the consumers of [`ReplayNode::for_consumers`] before it
/// plays without them: far beyond a node's start (a vision loading its targets), short of
/// an operator's patience.
pub const CONSUMER_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// The replay node.
pub struct ReplayNode {
    replayer: Replayer,
    /// The recordings still to play, and how.
    rest: std::collections::VecDeque<std::path::PathBuf>,
    speed: f64,
    host: Arc<dyn agvloc_bus::clock::Clock>,
    publishers: HashMap<&'static str, Box<dyn AnyPublisher>>,
    published: u64,
    skipped: u64,
    /// Whom it waits for before the first message (`None`: nobody, or no longer).
    waiting: Option<Waiting>,
}

struct Waiting {
    /// The nodes not yet heard from.
    nodes: Vec<&'static str>,
    /// Where they report.
    health: Subscriber<ipc::Service, HealthTopic>,
    /// Since when it waits (`None`: not yet stepped).
    since_ns: Option<u64>,
}

impl ReplayNode {
    /// Replays the device topics of `file` (or of every recording in the folder `file`, in
    /// name order) at `speed` (1 real time, 0 as fast as taken); frames of up to
    /// `max_frame_bytes`.
    pub fn new(
        bus: &Bus<ipc::Service>,
        file: &Path,
        speed: f64,
        max_frame_bytes: usize,
    ) -> anyhow::Result<Self> {
        let mut publishers = HashMap::new();
        for &t in DEVICE_TOPICS {
            let max =
                (agvloc_bus::topic::base_topic(t) == "camera/frame").then_some(max_frame_bytes);
            publishers.insert(t, dynamic::publisher(bus, t, max, Delivery::Lossless)?);
        }
        let mut rest = recordings(file)?;
        let first = rest
            .pop_front()
            .ok_or_else(|| anyhow::anyhow!("{}: no recording (*.mcap) in it", file.display()))?;
        let host = bus.clock().clone();
        Ok(Self {
            replayer: Self::replayer(&first, speed, &host)?,
            rest,
            speed,
            host,
            publishers,
            published: 0,
            skipped: 0,
            waiting: None,
        })
    }

    /// Plays nothing until each node of `nodes` (by its name on `health`) has reported
    /// itself, at most [`CONSUMER_WAIT`].
    pub fn for_consumers(
        mut self,
        bus: &Bus<ipc::Service>,
        nodes: &[&'static str],
    ) -> anyhow::Result<Self> {
        self.waiting = if nodes.is_empty() {
            None
        } else {
            Some(Waiting {
                nodes: nodes.to_vec(),
                health: bus.subscriber()?,
                since_ns: None,
            })
        };
        Ok(self)
    }

    /// Whether to play now: once every awaited node has reported, or the wait is over.
    fn consumers_ready(&mut self, now_ns: u64) -> anyhow::Result<bool> {
        let Some(w) = &mut self.waiting else {
            return Ok(true);
        };
        let since = *w.since_ns.get_or_insert(now_ns);
        while let Some(m) = w.health.receive()? {
            // The node's own report (the supervisor's for a node that failed or ended carries
            // its codes): the node was built, so its subscribers are there.
            let h = m.payload;
            let own = !matches!(
                h.last_error_code,
                ERROR_RESTARTING | ERROR_IN_FAULT | ERROR_FINISHED
            ) && h.status != HEALTH_FAULT;
            if own {
                let name = h.node_name();
                w.nodes.retain(|n| *n != name);
            }
        }
        if w.nodes.is_empty() {
            self.waiting = None;
            return Ok(true);
        }
        if now_ns.saturating_sub(since) >= CONSUMER_WAIT.as_nanos() as u64 {
            tracing::warn!(
                "{} did not report within {} s: replaying without waiting for it",
                w.nodes.join(", "),
                CONSUMER_WAIT.as_secs()
            );
            self.waiting = None;
            return Ok(true);
        }
        Ok(false)
    }
}

impl ReplayNode {
    fn replayer(
        file: &Path,
        speed: f64,
        host: &Arc<dyn agvloc_bus::clock::Clock>,
    ) -> anyhow::Result<Replayer> {
        Ok(Replayer::new(
            Reader::open(file)?,
            speed,
            Arc::new(ManualClock::new(0)),
            host.clone(),
        ))
    }
}

/// `file` itself, or the recordings (`*.mcap`) of the folder `file` in name order.
pub fn recordings(file: &Path) -> anyhow::Result<std::collections::VecDeque<std::path::PathBuf>> {
    if !file.is_dir() {
        return Ok([file.to_path_buf()].into());
    }
    let mut files: Vec<_> = std::fs::read_dir(file)
        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    Ok(files.into())
}

impl Node for ReplayNode {
    fn name(&self) -> &'static str {
        "replay"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        if !self.consumers_ready(now_ns)? {
            return Ok(Step::Wait(std::time::Duration::from_millis(5)));
        }
        // The wait before a message is as long as the recording's gap (a stop waits for it).
        let mut sleep = |d: std::time::Duration| {
            std::thread::sleep(d);
            true
        };
        let m = loop {
            match self.replayer.next_message(&mut sleep) {
                Some(m) => break m,
                None => match self.rest.pop_front() {
                    // The next recording, paced from its own first message.
                    Some(f) => self.replayer = Self::replayer(&f, self.speed, &self.host)?,
                    None => return Ok(Step::Ended),
                },
            }
        };
        let m = m?;
        let topic = dynamic::topic_name(&m.channel.topic).ok();
        match topic.and_then(|t| self.publishers.get_mut(t)) {
            Some(p) => {
                p.publish_wire(&m.data)?;
                self.published += 1;
            }
            None => self.skipped += 1,
        }
        Ok(Step::Busy)
    }

    fn counters(&self) -> Counters {
        Counters {
            connected: true,
            messages_in: self.published + self.skipped,
            messages_out: self.published,
            errors: 0,
            last_error_code: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_folder_is_its_recordings_in_name_order_and_a_file_is_itself() {
        let dir = crate::scratch::scratch_dir("replay-dir");
        for n in [
            "blackbox-2.mcap",
            "notes.txt",
            "blackbox-1.mcap",
            "blackbox-10.mcap",
        ] {
            std::fs::write(dir.join(n), b"").unwrap();
        }
        let names: Vec<String> = super::recordings(&dir)
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        // Name order: the black box's names are fixed-width times, so this is time order.
        assert_eq!(
            names,
            ["blackbox-1.mcap", "blackbox-10.mcap", "blackbox-2.mcap"]
        );
        let one = dir.join("blackbox-1.mcap");
        assert_eq!(super::recordings(&one).unwrap(), std::slice::from_ref(&one));
    }
}

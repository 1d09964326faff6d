//! The replay node: what the device nodes published, re-published from a recording (the
//! black box, `agvloc record`) with its original headers and at its pace, so that the
//! processing nodes (vision, fusion, gateway) run on an incident again
//! (`agvloc run --config F --replay FILE`, docs/deployment.md).

use crate::{Counters, Node, Step};
use agvloc_bus::clock::ManualClock;
use agvloc_bus::dynamic::{self, AnyPublisher};
use agvloc_bus::{ipc, Bus, Delivery};
use agvloc_record::{Reader, Replayer};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

/// The topics of the device nodes: what a replay re-publishes. The processing nodes' own
/// outputs in the file (`vision/*`, `fusion/pose`) are left out: the nodes make them anew.
pub const DEVICE_TOPICS: &[&str] = &[
    "camera/frame",
    "platform/state",
    "imu/sample",
    "plc/wheels",
    "odometry/twist",
    "gateway/command",
];

/// The replay node.
pub struct ReplayNode {
    replayer: Replayer,
    publishers: HashMap<&'static str, Box<dyn AnyPublisher>>,
    published: u64,
    skipped: u64,
}

impl ReplayNode {
    /// Replays the device topics of `file` at `speed` (1 real time, 0 as fast as taken);
    /// frames of up to `max_frame_bytes`.
    pub fn new(
        bus: &Bus<ipc::Service>,
        file: &Path,
        speed: f64,
        max_frame_bytes: usize,
    ) -> anyhow::Result<Self> {
        let mut publishers = HashMap::new();
        for &t in DEVICE_TOPICS {
            let max = (t == "camera/frame").then_some(max_frame_bytes);
            publishers.insert(t, dynamic::publisher(bus, t, max, Delivery::Lossless)?);
        }
        Ok(Self {
            replayer: Replayer::new(
                Reader::open(file)?,
                speed,
                Arc::new(ManualClock::new(0)),
                bus.clock().clone(),
            ),
            publishers,
            published: 0,
            skipped: 0,
        })
    }
}

impl Node for ReplayNode {
    fn name(&self) -> &'static str {
        "replay"
    }

    fn step(&mut self, _now_ns: u64) -> anyhow::Result<Step> {
        // The wait before a message is as long as the recording's gap (a stop waits for it).
        let mut sleep = |d: std::time::Duration| {
            std::thread::sleep(d);
            true
        };
        let Some(m) = self.replayer.next_message(&mut sleep) else {
            return Ok(Step::Ended);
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

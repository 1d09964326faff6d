//! The replay node: what the device nodes published, re-published from a recording (the
//! black box, `agvloc record`) with its original headers and at its pace, so that the
//! processing nodes (vision, fusion, gateway) run on an incident again
//! (`agvloc run --config F --replay FILE`, docs/deployment.md). A folder is its recordings
//! (`*.mcap`, a black box's ring) one after the other, in the order of their names (the black
//! box names its segments by their start).

use crate::{Counters, Node, Step};
use agvloc_bus::clock::ManualClock;
use agvloc_bus::dynamic::{self, AnyPublisher};
use agvloc_bus::{ipc, Bus, Delivery};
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
        })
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

    fn step(&mut self, _now_ns: u64) -> anyhow::Result<Step> {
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
        let _ = std::fs::remove_dir_all(&dir);
    }
}

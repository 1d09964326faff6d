//! The camera node on the bus: [`CameraNode`] (the driver, its exposure and window
//! controllers, reopening) publishing `camera/frame` without a copy, fed back by the vision's
//! `vision/blobs` and `vision/pose`.

use crate::{Counters, Node, Step};
use agvloc_bus::topic::{
    CameraFrameTopic, Chain, SliceTopic, Topic, VisionBlobsTopic, VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus, FramePublisher, Subscriber};
use agvloc_camera::node::{self, Discard, FrameSink, NodeConfig, State};
use agvloc_camera::{Camera, CameraError};
use std::collections::{BTreeSet, VecDeque};

/// How the node opens its camera (again, after a failure).
pub type Opener = Box<dyn FnMut() -> Result<Box<dyn Camera>, CameraError>>;

/// Loans the camera's publisher may hold: its stream buffers and one being sent.
pub fn frame_loans() -> usize {
    #[cfg(feature = "aravis")]
    {
        agvloc_camera::gige::STREAM_BUFFERS + 2
    }
    #[cfg(not(feature = "aravis"))]
    {
        2
    }
}

/// A frame's blobs (u, v, peak) waiting for its pose, with the host time they came.
type Seen = (u64, Vec<(f64, f64, f64)>, u64);

/// The bus side: the frame publisher and the vision's feedback.
struct Feedback {
    frames: FramePublisher<ipc::Service>,
    blobs: Subscriber<ipc::Service, VisionBlobsTopic>,
    poses: Subscriber<ipc::Service, VisionPoseTopic>,
    seen: VecDeque<Seen>,
    posed: BTreeSet<u64>,
}

/// The camera node: publishing on the bus, or (without a bus) grabbing into nothing.
pub struct CameraBusNode {
    node: node::CameraNode<Opener>,
    bus: Option<Feedback>,
    discard: Discard,
    blob_view: Option<(usize, f64)>,
    count: Option<u64>,
    chain: Chain,
}

impl CameraBusNode {
    /// The node: frames onto `bus` (frames up to `max_frame_bytes`) when given; it ends after
    /// `count` published frames.
    pub fn new(
        config: NodeConfig,
        open: Opener,
        bus: Option<&Bus<ipc::Service>>,
        max_frame_bytes: usize,
        count: Option<u64>,
        chain: Chain,
    ) -> anyhow::Result<Self> {
        let node = node::CameraNode::new(config, open).map_err(anyhow::Error::msg)?;
        let bus = match bus {
            Some(b) => Some(Feedback {
                frames: b.slice_publisher_at::<CameraFrameTopic>(
                    chain.topic(CameraFrameTopic::NAME),
                    max_frame_bytes,
                    agvloc_bus::Delivery::Live,
                    frame_loans(),
                )?,
                blobs: b.subscriber_at(chain.topic(VisionBlobsTopic::NAME))?,
                poses: b.subscriber()?,
                seen: VecDeque::new(),
                posed: BTreeSet::new(),
            }),
            None => None,
        };
        Ok(Self {
            node,
            bus,
            discard: Discard::default(),
            blob_view: None,
            count,
            chain,
        })
    }

    /// The driver's node (its state, counters, window, exposure).
    pub fn camera(&self) -> &node::CameraNode<Opener> {
        &self.node
    }

    /// The newest frame's blob count and brightest peak, from `vision/blobs`.
    pub fn blob_view(&self) -> Option<(usize, f64)> {
        self.blob_view
    }

    /// The state as a person reads it: `streaming`, `reopening (attempt N: why)`, `ended`.
    pub fn state_text(&self) -> String {
        match self.node.state() {
            State::Streaming => "streaming".to_owned(),
            State::Opening {
                attempt,
                last_error,
                ..
            } => format!(
                "reopening (attempt {attempt}{})",
                last_error
                    .as_ref()
                    .map_or(String::new(), |e| format!(": {e}"))
            ),
            State::Ended => "ended".to_owned(),
        }
    }

    fn feedback(&mut self, now: u64) -> anyhow::Result<()> {
        let Some(f) = self.bus.as_mut() else {
            return Ok(());
        };
        // The vision publishes a frame's blobs, then its pose if it got one, frame after
        // frame: a frame's blobs wait here until its pose came, or a later frame's blobs did
        // (so it had none), or half a second passed (the last frame before a pause).
        while let Some(m) = f.blobs.receive()? {
            let n = (m.payload.count as usize).min(m.payload.blobs.len());
            let list: Vec<(f64, f64, f64)> = m.payload.blobs[..n]
                .iter()
                .map(|b| (f64::from(b.u_px), f64::from(b.v_px), f64::from(b.peak)))
                .collect();
            self.blob_view = Some((n, list.iter().map(|b| b.2).fold(0.0, f64::max)));
            f.seen.push_back((m.header.t_event_ns, list, now));
        }
        // `vision/pose` is shared by the cameras: this one's poses only.
        let camera = self.chain.camera_id();
        while let Some(pm) = f.poses.receive()? {
            if pm.payload.camera_id == camera {
                f.posed.insert(pm.header.t_event_ns);
            }
        }
        while let Some((t, _, seen_ns)) = f.seen.front() {
            let has_pose = f.posed.contains(t);
            let decided =
                has_pose || f.seen.len() > 1 || now.saturating_sub(*seen_ns) > 500_000_000;
            if !decided {
                break;
            }
            if let Some((t, list, _)) = f.seen.pop_front() {
                self.node.on_vision(t, &list, has_pose, &mut f.frames)?;
                f.posed.retain(|p| *p > t);
            }
        }
        Ok(())
    }
}

impl Node for CameraBusNode {
    fn name(&self) -> &'static str {
        self.chain.node("camera")
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        if self
            .count
            .is_some_and(|c| self.node.counters().published >= c)
        {
            return Ok(Step::Ended);
        }
        let sink: &mut dyn FrameSink = match self.bus.as_mut() {
            Some(f) => &mut f.frames,
            None => &mut self.discard,
        };
        let step = match self.node.step(now_ns, sink)? {
            node::Step::Ended => return Ok(Step::Ended),
            node::Step::Wait(d) => Step::Wait(d),
            node::Step::Published(_) => Step::Busy,
            node::Step::Idle => Step::Idle,
        };
        self.feedback(now_ns)?;
        Ok(step)
    }

    fn counters(&self) -> Counters {
        let c = self.node.counters();
        Counters {
            connected: matches!(self.node.state(), State::Streaming),
            messages_in: c.frames,
            messages_out: c.published,
            errors: c.errors(),
            last_error_code: 0,
        }
    }

    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        self.node.stop();
        Ok(())
    }
}

//! The vision node: `camera/frame` and `platform/state` in; `vision/blobs` and `vision/pose`
//! out, stamped with each frame's exposure. The logic is [`VisionCore`]; this is its adapter
//! to the bus.

use crate::convert::{blobs_payload, feed_frame, fix_payload};
use crate::{Counters, Node, Step};
use agvloc_bus::topic::{
    CameraFrameTopic, Chain, PlatformStateTopic, SliceTopic, Topic, VisionBlobsTopic,
    VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus, FrameSubscriber, Publisher, Subscriber};
use agvloc_fusion::vision_node::{FrameError, FrameOutput, VisionCore};
use std::collections::VecDeque;
use std::time::Duration;

/// Counters of the vision node.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct VisionCounters {
    /// Frames taken.
    pub frames: u64,
    /// Poses published.
    pub poses: u64,
    /// Of them, by tracking (the prediction's LED ids).
    pub tracked: u64,
    /// Frames without a pose.
    pub no_pose: u64,
    /// Frames without a platform angle at their time.
    pub no_platform_angle: u64,
    /// Frames exposed while the head turned to another target (no pose).
    pub platform_turning: u64,
    /// Frames refused (size, format).
    pub bad_frames: u64,
}

/// The vision node.
pub struct VisionNode {
    frames: FrameSubscriber<ipc::Service>,
    platform: Subscriber<ipc::Service, PlatformStateTopic>,
    poses: Publisher<ipc::Service, VisionPoseTopic>,
    blobs: Publisher<ipc::Service, VisionBlobsTopic>,
    core: VisionCore,
    /// (exposure, frame sequence number) of the frames not yet put out.
    seqs: VecDeque<(u64, u32)>,
    count: Option<u64>,
    n: VisionCounters,
    chain: Chain,
}

impl VisionNode {
    /// The node on `bus` around `core`, stopping after `count` frames if given.
    pub fn new(
        bus: &Bus<ipc::Service>,
        core: VisionCore,
        count: Option<u64>,
        chain: Chain,
    ) -> anyhow::Result<Self> {
        let live = agvloc_bus::Delivery::Live;
        Ok(Self {
            frames: bus.slice_subscriber_at(chain.topic(CameraFrameTopic::NAME))?,
            platform: bus.subscriber_at(chain.topic(PlatformStateTopic::NAME))?,
            poses: bus.publisher()?,
            blobs: bus.publisher_at(chain.topic(VisionBlobsTopic::NAME), live)?,
            core,
            seqs: VecDeque::new(),
            count,
            n: VisionCounters::default(),
            chain,
        })
    }

    /// The node's counters.
    pub fn vision_counters(&self) -> VisionCounters {
        self.n
    }

    fn publish(&mut self, outs: Vec<FrameOutput>) -> anyhow::Result<()> {
        for o in outs {
            let seq = self
                .seqs
                .iter()
                .position(|(t, _)| *t == o.t_ns)
                .and_then(|i| self.seqs.remove(i))
                .map_or(0, |(_, s)| s);
            self.blobs.publish(o.t_ns, &blobs_payload(&o))?;
            match &o.fix {
                Ok(f) => {
                    self.n.poses += 1;
                    if f.method == agvloc_fusion::vision::Method::Tracking {
                        self.n.tracked += 1;
                    }
                }
                Err(FrameError::NoPlatformAngle) => self.n.no_platform_angle += 1,
                Err(FrameError::PlatformTurning { .. }) => self.n.platform_turning += 1,
                Err(FrameError::Vision(e)) => {
                    self.n.no_pose += 1;
                    tracing::debug!("vision: frame at {} ns: {e}", o.t_ns);
                }
            }
            if let Some(mut p) = fix_payload(&o, seq) {
                p.camera_id = self.chain.camera_id();
                self.poses.publish(o.t_ns, &p)?;
            }
        }
        Ok(())
    }

    /// Every platform reading published before a frame is taken before that frame: the queue
    /// is drained again after each frame arrives (a reading published before the frame is in
    /// its queue by then), so a replay gives the same poses at any speed.
    fn readings(&mut self) -> anyhow::Result<bool> {
        let mut any = false;
        while let Some(m) = self.platform.receive()? {
            any = true;
            let angle = m.payload.angle_deg.to_radians();
            let target = m.payload.target_angle_deg.to_radians();
            let outs = self
                .core
                .platform_toward(m.header.t_event_ns, angle, target);
            self.publish(outs)?;
        }
        Ok(any)
    }

    fn done(&self) -> bool {
        let n = &self.n;
        self.count
            .is_some_and(|c| n.poses + n.no_pose + n.no_platform_angle + n.platform_turning >= c)
    }
}

impl Node for VisionNode {
    fn name(&self) -> &'static str {
        self.chain.node("vision")
    }

    fn step(&mut self, _now_ns: u64) -> anyhow::Result<Step> {
        if self.done() {
            return Ok(Step::Ended);
        }
        let mut got = self.readings()?;
        while let Some(s) = self.frames.receive()? {
            got = true;
            self.readings()?;
            self.n.frames += 1;
            let h = *s.header();
            self.seqs.push_back((h.msg.t_event_ns, h.msg.seq as u32));
            match feed_frame(&mut self.core, &h, s.pixels()) {
                Ok(outs) => self.publish(outs)?,
                Err(e) => {
                    self.seqs.pop_back();
                    self.n.bad_frames += 1;
                    tracing::warn!("vision: frame {} refused: {e}", h.msg.seq);
                }
            }
            if self.done() {
                return Ok(Step::Ended);
            }
        }
        if got {
            return Ok(Step::Busy);
        }
        self.poses.update_connections()?;
        std::thread::sleep(Duration::from_millis(1));
        Ok(Step::Idle)
    }

    fn counters(&self) -> Counters {
        let n = &self.n;
        Counters {
            connected: true,
            messages_in: n.frames,
            messages_out: n.poses,
            errors: n.bad_frames + n.no_platform_angle,
            last_error_code: 0,
        }
    }

    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        let outs = self.core.finish();
        self.publish(outs)
    }
}

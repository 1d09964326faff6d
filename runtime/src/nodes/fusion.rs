//! The fusion node: `odometry/twist`, `imu/sample`, `vision/pose` and the gateway's commands
//! in; [`FusionCore`] (the estimator of docs/design.md §3.10–3.12); `fusion/pose` out at a
//! fixed rate of message time.
//!
//! Messages of the three topics are merged in the order they were published (their header's
//! publish time, which a replay keeps), through a short reorder window, so that the same
//! messages always give the same poses, live or replayed. The window is judged on message
//! time and on the clock passed in, never on a clock the node reads itself.
//!
//! While the supervisor reports the system in `fault` (a node that keeps failing, on
//! `health` as node `supervisor`), every pose goes out with state `fault`.

use crate::convert::{pose_payload, twist_message, vision_message};
use crate::{Counters, Node, Step};
use agvloc_bus::payload::{MsgHeader, HEALTH_FAULT, STATE_FAULT};
use agvloc_bus::topic::{
    FusionPoseTopic, GatewayCommandTopic, HealthTopic, ImuSampleTopic, OdometryTwistTopic,
    VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus, Delivery, Publisher, Subscriber};
use agvloc_fusion::handover::Placement;
use agvloc_fusion::node::{FusionCore, Message, NodeConfig, MAX_CAMERAS};
use nalgebra::{Matrix3, Vector3};
use std::time::Duration;

/// The uncertainty a pose set by the PLC's command is given: 10 mm, 0.1° (the PLC says where
/// the AGV is, not how well it knows it).
const SET_POSE_SD_M: f64 = 0.010;
/// See [`SET_POSE_SD_M`].
const SET_POSE_SD_RAD: f64 = 0.1 * std::f64::consts::PI / 180.0;
/// Messages held until this much younger (publish time) than the newest, or the bus is idle.
const REORDER_NS: u64 = 20_000_000;
/// Publish times this far behind the newest seen mean a new stream, not late messages.
const RESTART_NS: u64 = 10_000_000_000;
/// Idle time (on the clock passed in) after which everything held is processed.
const IDLE_NS: u64 = 30_000_000;
/// With two cameras, one that has given no pose the filter used for this long of message time
/// is said not to contribute (on `log`), ns: longer than a hand-over's turn (2.5–3.4 s on the
/// long path), so that a turn is not reported.
pub const CONTRIBUTING_NS: u64 = 5_000_000_000;

/// Which cameras contribute to the fused pose: each one that gave a pose the filter used within
/// [`CONTRIBUTING_NS`] of message time. A camera that never does is reported once the first
/// window since the first message has passed.
#[derive(Debug, Clone, Default)]
pub struct Contribution {
    first_ns: Option<u64>,
    used: [u64; MAX_CAMERAS],
    last_used_ns: [Option<u64>; MAX_CAMERAS],
    /// As last reported (none: not yet judged).
    contributing: [Option<bool>; MAX_CAMERAS],
}

impl Contribution {
    /// Takes the filter's count of used poses per camera after a message of time `t_ns`;
    /// returns the cameras whose contribution changed, with whether they contribute now.
    pub fn observe(&mut self, t_ns: u64, used: [u64; MAX_CAMERAS]) -> Vec<(usize, bool)> {
        let first = *self.first_ns.get_or_insert(t_ns);
        let mut changed = Vec::new();
        for (c, n) in used.into_iter().enumerate() {
            if n > self.used[c] {
                self.last_used_ns[c] = Some(t_ns);
            }
            self.used[c] = n;
            let now =
                self.last_used_ns[c].is_some_and(|t| t_ns.saturating_sub(t) <= CONTRIBUTING_NS);
            // A camera not heard from yet is judged after a first window.
            let judged = now || t_ns.saturating_sub(first) > CONTRIBUTING_NS;
            if judged && self.contributing[c] != Some(now) {
                self.contributing[c] = Some(now);
                changed.push((c, now));
            }
        }
        changed
    }

    /// Whether each camera contributes now.
    pub fn contributing(&self) -> [bool; MAX_CAMERAS] {
        self.contributing.map(|c| c == Some(true))
    }
}

/// The node's counters beyond the core's.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct FusionCounters {
    /// Poses published.
    pub poses: u64,
    /// Twists flagged invalid or not finite.
    pub invalid_twists: u64,
    /// IMU samples not finite.
    pub invalid_imu: u64,
    /// Vision poses not finite.
    pub invalid_vision: u64,
    /// Filter resets by the PLC's command.
    pub resets: u64,
    /// Poses set by the PLC's command.
    pub set_poses: u64,
    /// Poses published with state `fault` (the system was in fault).
    pub fault_poses: u64,
}

/// The fusion node.
pub struct FusionNode {
    twist: Subscriber<ipc::Service, OdometryTwistTopic>,
    imu: Subscriber<ipc::Service, ImuSampleTopic>,
    vision: Subscriber<ipc::Service, VisionPoseTopic>,
    commands: Subscriber<ipc::Service, GatewayCommandTopic>,
    health: Subscriber<ipc::Service, HealthTopic>,
    out: Publisher<ipc::Service, FusionPoseTopic>,
    config: NodeConfig,
    core: FusionCore,
    /// (publish time, topic rank, seq) orders the merge.
    held: Vec<((u64, u8, u64), Message, u32)>,
    leds: u32,
    seen_ns: u64,
    last_input_ns: u64,
    system_fault: bool,
    count: Option<u64>,
    n: FusionCounters,
    contribution: Contribution,
    placements: Vec<Placement>,
    relation_logged_ns: u64,
}

/// How often (message time) the node logs the relation between its two chains, ns.
const RELATION_LOG_NS: u64 = 60_000_000_000;

impl FusionNode {
    /// The node on `bus`, stopping after `count` poses if given, publishing `fusion/pose`
    /// with `delivery`: [`Delivery::Live`] on the AGV (a slow reader loses its oldest poses
    /// and never holds the fusion), [`Delivery::Lossless`] for a replay as fast as possible
    /// whose reader must get every pose (it then holds the fusion while it is full; the topic
    /// must have been created without overflow, see [`FusionNode::output_overflows`]).
    pub fn new(
        bus: &Bus<ipc::Service>,
        config: NodeConfig,
        count: Option<u64>,
        delivery: Delivery,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            twist: bus.subscriber()?,
            imu: bus.subscriber()?,
            vision: bus.subscriber()?,
            commands: bus.subscriber()?,
            health: bus.subscriber()?,
            out: bus.publisher_with(delivery)?,
            core: FusionCore::new(config),
            config,
            held: Vec::new(),
            leds: 0,
            seen_ns: 0,
            last_input_ns: 0,
            system_fault: false,
            count,
            n: FusionCounters::default(),
            contribution: Contribution::default(),
            placements: Vec::new(),
            relation_logged_ns: 0,
        })
    }

    /// The node told where the hall's targets stand (their placement from `calibrate
    /// target`): each vision pose's vibration is then grown to the distance and view angle it
    /// was seen from ([`agvloc_fusion::node::NodeConfig::vision_vibration_at_m`]).
    pub fn with_placements(mut self, placements: Vec<Placement>) -> Self {
        self.placements = placements;
        self
    }

    /// Whether `fusion/pose` drops a full reader's oldest poses: it was created by a live node
    /// or reader (with overflow), so even a [`Delivery::Lossless`] node cannot hold for one.
    pub fn output_overflows(&self) -> bool {
        self.out.overflows()
    }

    /// The core (its statistics, its estimator).
    pub fn core(&self) -> &FusionCore {
        &self.core
    }

    /// The node's own counters.
    pub fn fusion_counters(&self) -> FusionCounters {
        self.n
    }

    fn done(&self) -> bool {
        self.count.is_some_and(|c| self.n.poses >= c)
    }

    fn commands(&mut self) -> anyhow::Result<bool> {
        let mut got = false;
        let key = |h: &MsgHeader, rank: u8| (h.t_publish_ns, rank, h.seq);
        while let Some(m) = self.commands.receive()? {
            got = true;
            match m.payload.command {
                agvloc_bus::payload::COMMAND_RESET_FILTER => {
                    // Everything held or filtered so far is dropped: the filter starts again
                    // from the next vision fix, as at start.
                    tracing::warn!(seq = m.payload.sequence, "gateway: filter reset");
                    self.core = FusionCore::new(self.config);
                    self.held.clear();
                    self.seen_ns = 0;
                    self.n.resets += 1;
                }
                agvloc_bus::payload::COMMAND_SET_POSE => {
                    let c = m.payload;
                    let pose = Vector3::new(c.x_m, c.y_m, c.yaw_rad);
                    if pose.iter().all(|v| v.is_finite()) {
                        tracing::warn!(
                            seq = c.sequence,
                            x_m = c.x_m,
                            y_m = c.y_m,
                            "gateway: set pose"
                        );
                        let (p, r) = (
                            SET_POSE_SD_M * SET_POSE_SD_M,
                            SET_POSE_SD_RAD * SET_POSE_SD_RAD,
                        );
                        let msg = Message::SetPose {
                            t_ns: m.header.t_event_ns,
                            pose,
                            cov: Matrix3::from_diagonal(&Vector3::new(p, p, r)),
                        };
                        self.held.push((key(&m.header, 3), msg, 0));
                        self.n.set_poses += 1;
                    }
                }
                other => tracing::info!(command = other, "gateway command not for the fusion node"),
            }
        }
        while let Some(m) = self.health.receive()? {
            if m.payload.node_name() == crate::supervisor::SUPERVISOR_NODE {
                let fault = m.payload.status == HEALTH_FAULT;
                if fault != self.system_fault {
                    tracing::warn!(fault, "fusion: the system's fault state changed");
                }
                self.system_fault = fault;
            }
        }
        Ok(got)
    }

    /// With a back camera's chain: says on `log` when a camera starts or stops contributing,
    /// and every [`RELATION_LOG_NS`] of message time what the two chains disagree by.
    fn report_cameras(&mut self, t_ns: u64) {
        if self.config.back.is_none() {
            return;
        }
        if let Some(r) = self.core.chain_relation() {
            if r.pairs > 0 && t_ns >= self.relation_logged_ns.saturating_add(RELATION_LOG_NS) {
                self.relation_logged_ns = t_ns;
                tracing::info!(
                    pairs = r.pairs,
                    back_minus_front_x_mm = r.d[0] * 1e3,
                    back_minus_front_y_mm = r.d[1] * 1e3,
                    sd_mm = r.sd[0].max(r.sd[1]) * 1e3,
                    front_range_scale_ppm = r.range_scale[0].0 * 1e6,
                    back_range_scale_ppm = r.range_scale[1].0 * 1e6,
                    "fusion: the chains' relation, as learnt from both cameras' frames"
                );
            }
        }
        let used = self.core.stats().vision_used_by_camera;
        for (camera, now) in self.contribution.observe(t_ns, used) {
            let which = if camera == 0 { "front" } else { "back" };
            if now {
                tracing::info!(camera, "fusion: camera {camera} ({which}) contributes");
            } else {
                tracing::warn!(
                    camera,
                    "fusion: camera {camera} ({which}) has given no usable pose for {} s",
                    CONTRIBUTING_NS / 1_000_000_000
                );
            }
        }
    }

    /// Whether each camera (front, back) contributes to the pose now: it gave a pose the
    /// filter used within [`CONTRIBUTING_NS`].
    pub fn cameras_contributing(&self) -> [bool; MAX_CAMERAS] {
        self.contribution.contributing()
    }

    fn inputs(&mut self) -> anyhow::Result<bool> {
        let key = |h: &MsgHeader, rank: u8| (h.t_publish_ns, rank, h.seq);
        let mut got = false;
        while let Some(m) = self.twist.receive()? {
            got = true;
            match twist_message(m.header.t_event_ns, &m.payload) {
                Some(msg) => self.held.push((key(&m.header, 0), msg, 0)),
                None => self.n.invalid_twists += 1,
            }
        }
        while let Some(m) = self.imu.receive()? {
            got = true;
            if !m.payload.yaw_rate_radps.is_finite() {
                self.n.invalid_imu += 1;
                continue;
            }
            let msg = Message::YawRate {
                t_ns: m.header.t_event_ns,
                omega_radps: m.payload.yaw_rate_radps,
            };
            self.held.push((key(&m.header, 1), msg, 0));
        }
        while let Some(m) = self.vision.receive()? {
            got = true;
            if !agvloc_bus::wire::WireField::is_finite(&m.payload) {
                self.n.invalid_vision += 1;
                continue;
            }
            let msg = vision_message(m.header.t_event_ns, &m.payload, &self.placements);
            self.held
                .push((key(&m.header, 2), msg, m.payload.leds_used));
        }
        Ok(got)
    }
}

impl Node for FusionNode {
    fn name(&self) -> &'static str {
        "fusion"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        if self.done() {
            return Ok(Step::Ended);
        }
        let got = self.commands()? | self.inputs()?;
        if got {
            self.last_input_ns = now_ns;
        }
        let held = &mut self.held;
        held.sort_by_key(|h| h.0);
        // Safe to release: what is REORDER_NS older than the newest message (sources publish
        // from several processes), and never newer than the newest seen by the previous pass.
        // Every message published before that one was in its queue when this pass began and
        // has been taken now, whatever the speed of the publisher (a replay as fast as
        // possible publishes many "milliseconds" of publish time in one pass).
        let held_newest = held.last().map_or(0, |h| h.0 .0);
        if held_newest > 0 && held_newest.saturating_add(RESTART_NS) < self.seen_ns {
            // Publish times far behind what was seen: a new source (a second replay), or the
            // seen time came from an outlier. Judge from what comes now.
            self.seen_ns = held_newest;
        }
        let newest = self.seen_ns.max(held_newest);
        let horizon = newest.saturating_sub(REORDER_NS).min(self.seen_ns);
        self.seen_ns = newest;
        let idle = now_ns.saturating_sub(self.last_input_ns) >= IDLE_NS;
        let ready = if idle {
            held.len()
        } else {
            held.partition_point(|h| h.0 .0 <= horizon)
        };
        let batch: Vec<_> = held.drain(..ready).collect();
        for (_, msg, n) in batch {
            // The LEDs of the last vision pose the node took (not one of a camera it has no
            // chain for).
            let taken = self.core.stats().vision_by_camera;
            let t_ns = msg.t_ns();
            let vision = matches!(msg, Message::Vision { .. });
            let pushed = self.core.push(msg);
            if vision && self.core.stats().vision_by_camera != taken {
                self.leds = n;
            }
            self.report_cameras(t_ns);
            match pushed {
                Ok(Some(e)) => {
                    let mut p = pose_payload(&e, self.leds);
                    if self.system_fault {
                        p.state = STATE_FAULT;
                        self.n.fault_poses += 1;
                    }
                    self.out.publish(e.t_ns, &p)?;
                    self.n.poses += 1;
                    if self.done() {
                        return Ok(Step::Ended);
                    }
                }
                Ok(None) => {}
                // Counted by the core (its `errors`), reported on health as `degraded`.
                Err(e) => tracing::warn!("fusion: {e}"),
            }
        }
        if got {
            return Ok(Step::Busy);
        }
        self.out.update_connections()?;
        std::thread::sleep(Duration::from_millis(1));
        Ok(Step::Idle)
    }

    fn counters(&self) -> Counters {
        let s = self.core.stats();
        let n = &self.n;
        Counters {
            connected: true,
            messages_in: s.messages,
            messages_out: n.poses,
            errors: s.errors
                + n.invalid_twists
                + n.invalid_imu
                + n.invalid_vision
                + s.unknown_camera,
            last_error_code: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{Contribution, CONTRIBUTING_NS};

    #[test]
    fn a_camera_contributes_while_its_poses_are_used_and_stops_after_the_window() {
        let s = 1_000_000_000u64;
        let mut c = Contribution::default();
        // The front camera's first used pose; the back one's pose taken but gated out.
        assert_eq!(c.observe(s, [1, 0]), [(0, true)]);
        assert_eq!(c.observe(2 * s, [1, 0]), []);
        // A camera never used from the start is reported after the first window.
        let mut never = Contribution::default();
        assert_eq!(never.observe(s, [1, 0]), [(0, true)]);
        assert_eq!(never.observe(s + CONTRIBUTING_NS - 1, [2, 0]), []);
        assert_eq!(never.observe(s + CONTRIBUTING_NS + 1, [3, 0]), [(1, false)]);
        assert_eq!(never.observe(s + CONTRIBUTING_NS + 2, [4, 0]), []);
        assert_eq!(c.observe(3 * s, [2, 1]), [(1, true)]);
        // A turn of 4 s without a used front pose is not reported …
        assert_eq!(c.observe(3 * s + CONTRIBUTING_NS - s, [2, 2]), []);
        assert_eq!(c.contributing(), [true, true]);
        // … a block beyond the window is, once; and the return.
        let late = 3 * s + CONTRIBUTING_NS + 1;
        assert_eq!(c.observe(late, [2, 3]), [(0, false)]);
        assert_eq!(c.observe(late + s, [2, 4]), []);
        assert_eq!(c.contributing(), [false, true]);
        assert_eq!(c.observe(late + 2 * s, [3, 5]), [(0, true)]);
        assert_eq!(c.contributing(), [true, true]);
    }
}

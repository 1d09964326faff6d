//! The platform and IMU nodes: the serial devices (docs/protocols.md §1–§2) on the bus, with
//! their raw traffic on `raw/platform` / `raw/imu` for the black box and replays.

use crate::replay::{ReceptionClock, ReplayLink};
use crate::{Counters, Node, Step};
use agvloc_bus::clock::Clock;
use agvloc_bus::payload::{MsgHeader, PlatformState, RawHeader, DIRECTION_RX, DIRECTION_TX};
use agvloc_bus::topic::{
    Chain, GatewayCommandTopic, ImuSampleTopic, OdometryTwistTopic, PlatformStateTopic, SliceTopic,
    Topic, VisionBlobsTopic, VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus, Publisher, Subscriber};
use agvloc_imu::{ImuReading, XbusImu};
use agvloc_platform::servo::{Action, Servo, ServoConfig, Sighting};
use agvloc_platform::{PanHead, PelcoHead};
use agvloc_serial::{Direction, Link, SerialConfig, SerialLink, Tapped};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Where a serial device is: a port, or the device's side of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SerialSource {
    /// A serial port at this baud rate (8N1).
    Port(PathBuf, u32),
    /// What the device sent in a recording (its `raw/*` channel), as fast as it is read.
    Replay(PathBuf),
}

/// An opened serial link, and the clock its received bytes are stamped with: the host's for
/// a port, the recorded reception times for a replay.
pub struct OpenedLink {
    /// The link.
    pub link: Box<dyn Link>,
    /// The clock of its reception times.
    pub clock: Arc<dyn Clock>,
    /// Whether it is a replay (it ends).
    pub replay: bool,
}

impl SerialSource {
    /// Opens the source; `T` is the device's raw topic. With `tap`, every chunk (both ways)
    /// is also published on `T`, stamped on `host`.
    pub fn open<T: SliceTopic<Header = RawHeader>>(
        &self,
        tap: Option<&Bus<ipc::Service>>,
        host: Arc<dyn Clock>,
    ) -> anyhow::Result<OpenedLink> {
        self.open_at::<T>(T::NAME, tap, host)
    }

    /// [`Self::open`] with the raw topic under the name `raw` (a camera chain's:
    /// `back/raw/platform`).
    pub fn open_at<T: SliceTopic<Header = RawHeader>>(
        &self,
        raw: &'static str,
        tap: Option<&Bus<ipc::Service>>,
        host: Arc<dyn Clock>,
    ) -> anyhow::Result<OpenedLink> {
        let (link, clock, replay): (Box<dyn Link>, Arc<dyn Clock>, bool) = match self {
            SerialSource::Replay(rec) => {
                let l = ReplayLink::open(rec, raw)?;
                let clock = Arc::new(l.reception_clock());
                (Box::new(l), clock, true)
            }
            SerialSource::Port(port, baud) => (
                Box::new(SerialLink::open(SerialConfig::new(port, *baud))?),
                host,
                false,
            ),
        };
        let Some(bus) = tap else {
            return Ok(OpenedLink {
                link,
                clock,
                replay,
            });
        };
        let mut raw =
            bus.slice_publisher_at::<T>(raw, T::DEFAULT_MAX_BYTES, agvloc_bus::Delivery::Live, 2)?;
        // What was received is stamped once: the time the tap records is the time the driver
        // reads (a shared cell), so that replaying the recording gives the same outputs.
        let received = Arc::new(AtomicU64::new(clock.now_ns()));
        let cell = received.clone();
        let stamp = clock;
        let link = Box::new(Tapped::new(link, move |dir, bytes: &[u8]| {
            let t = stamp.now_ns();
            if dir == Direction::Received {
                cell.store(t, Ordering::Release);
            }
            let header = RawHeader {
                msg: MsgHeader {
                    t_event_ns: t,
                    ..Default::default()
                },
                direction: match dir {
                    Direction::Received => DIRECTION_RX,
                    Direction::Sent => DIRECTION_TX,
                },
                link: 0,
            };
            if let Err(e) = raw.publish(header, bytes) {
                tracing::warn!(error = %e, "raw traffic not published");
            }
        }));
        Ok(OpenedLink {
            link,
            clock: Arc::new(ReceptionClock::shared(received)),
            replay,
        })
    }

    /// The path, for messages.
    pub fn path(&self) -> &Path {
        match self {
            SerialSource::Port(p, _) | SerialSource::Replay(p) => p,
        }
    }
}

/// How the platform node follows the target.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracking {
    /// Camera focal length, pixels.
    pub fx_px: f64,
    /// Camera principal point column, pixels.
    pub cx_px: f64,
    /// The head's pan speed at Pelco-D speed 0x3F, deg/s (its datasheet).
    pub pan_speed_dps: f64,
    /// Hand-over between several targets (docs/targets.md): aim from the fused pose.
    pub aim: Option<Aiming>,
}

/// What the platform node needs to choose a target and point at it from the fused pose
/// (`fusion/pose`): the targets' placements, where the camera's rotation centre is on the AGV,
/// the calibration's yaw offset, and the hand-over rule's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Aiming {
    /// The targets (their ids, centres and facings).
    pub targets: Vec<agvloc_fusion::handover::Placement>,
    /// The rotation centre, forward and left of the control centre, m.
    pub rotation_centre_body_m: nalgebra::Vector2<f64>,
    /// The vision calibration's yaw offset, rad.
    pub yaw_offset_rad: f64,
    /// The rule's settings.
    pub handover: agvloc_fusion::handover::HandoverConfig,
    /// With two cameras, on the back chain's platform: the chain it gives way to (the front
    /// one). While that camera is blind — its head turning (`platform/state`: more than
    /// [`AIM_TURNING_DEG`] from where it was sent) or no `vision/pose` of it for
    /// [`AIM_OTHER_BLIND_NS`] (blocked, away) — and this camera sees (a pose of its own within
    /// that time), this one does not turn to another target until its own has less than the
    /// rule's `give_way_s` left, so that the two are not blind together. The front platform
    /// gives way to no one (a fixed priority: two platforms deciding at once cannot both wait
    /// or both turn), as in the simulator.
    pub give_way_to: Option<Chain>,
}

/// A fused pose older than this is not aimed from, ns: the blob servo takes over.
pub const AIM_POSE_FRESH_NS: u64 = 500_000_000;
/// How often the platform node decides which target to look at, ns.
pub const AIM_DECIDE_NS: u64 = 200_000_000;
/// The other camera is blind when its last `vision/pose` is older than this, ns (a camera
/// gives 10–25 poses a second).
pub const AIM_OTHER_BLIND_NS: u64 = 500_000_000;
/// The other head is turning when it is further than this from the angle it was sent to,
/// degrees (the hand-over aims by absolute moves beyond 2°, and follows by speed within).
pub const AIM_TURNING_DEG: f64 = 2.0;
/// A target is aimed at only if the head can point at it this far inside its soft limits,
/// degrees (the servo stops turning 2° before a limit).
pub const AIM_LIMIT_MARGIN_DEG: f64 = 5.0;

/// The platform node's aiming from the fused pose, and what it decided.
struct Aim {
    aiming: Aiming,
    poses: Subscriber<ipc::Service, agvloc_bus::topic::FusionPoseTopic>,
    last_pose: Option<(u64, agvloc_bus::payload::FusionPose)>,
    current: Option<u16>,
    next_decision_ns: u64,
    handovers: u64,
    /// With another camera to give way to: what says whether it or this one is blind.
    other: Option<Blindness>,
    gave_way: u64,
}

/// Whether the camera a platform gives way to is blind, and whether its own camera sees: from
/// `vision/pose` (both cameras' poses) and the other chain's `platform/state`.
struct Blindness {
    poses: Subscriber<ipc::Service, VisionPoseTopic>,
    heads: Subscriber<ipc::Service, PlatformStateTopic>,
    /// The chains: this one, the other.
    chains: (Chain, Chain),
    /// The newest pose time of each, ns.
    newest_ns: (Option<u64>, Option<u64>),
    other_turning: bool,
}

impl Blindness {
    /// Takes what arrived; `(other blind, own sees)` at host time `t_ns`.
    fn judge(&mut self, t_ns: u64) -> anyhow::Result<(bool, bool)> {
        let (own, other) = self.chains;
        while let Some(m) = self.poses.receive()? {
            let t = Some(m.header.t_event_ns);
            if m.payload.camera_id == own.camera_id() {
                self.newest_ns.0 = self.newest_ns.0.max(t);
            } else if m.payload.camera_id == other.camera_id() {
                self.newest_ns.1 = self.newest_ns.1.max(t);
            }
        }
        while let Some(m) = self.heads.receive()? {
            let s = m.payload;
            let off = (s.target_angle_deg - s.angle_deg + 540.0).rem_euclid(360.0) - 180.0;
            self.other_turning = off.abs() > AIM_TURNING_DEG;
        }
        let fresh =
            |t: Option<u64>| t.is_some_and(|t| t_ns.saturating_sub(t) <= AIM_OTHER_BLIND_NS);
        Ok((
            self.other_turning || !fresh(self.newest_ns.1),
            fresh(self.newest_ns.0),
        ))
    }
}

/// One reading of the platform node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PanReading {
    /// When, host ns.
    pub t_ns: u64,
    /// The pan angle, degrees.
    pub pan_deg: f64,
}

/// The servo and what it follows: the blobs, the AGV's rotation, the PLC's commands.
type Servoing = (
    Servo,
    Subscriber<ipc::Service, VisionBlobsTopic>,
    Subscriber<ipc::Service, OdometryTwistTopic>,
    Subscriber<ipc::Service, GatewayCommandTopic>,
);

/// The platform node: polls the pan angle at 10 Hz and publishes `platform/state`; with
/// tracking, keeps the target centred from `vision/blobs`, leading the AGV's rotation from
/// `odometry/twist`, and searches on the gateway's "start target search".
pub struct PlatformNode {
    head: PelcoHead<Box<dyn Link>>,
    clock: Arc<dyn Clock>,
    state: Publisher<ipc::Service, PlatformStateTopic>,
    tracking: Option<Servoing>,
    aim: Option<Aim>,
    omega: f64,
    /// The head's recent readings (time ns, degrees), for the angle at a frame's exposure.
    pans: std::collections::VecDeque<(u64, f64)>,
    target: Option<f64>,
    last: Option<f64>,
    next_ns: u64,
    period_ns: u64,
    readings: u64,
    count: Option<u64>,
    replay: bool,
    latest: Option<PanReading>,
    command_errors: u64,
    stopped: bool,
    chain: Chain,
}

impl PlatformNode {
    /// The node of camera chain `chain` on `bus` driving `head` (its link opened by
    /// [`SerialSource::open`], readings stamped on `clock`); `track` turns the servo on; it
    /// ends after `count` readings.
    pub fn new(
        bus: &Bus<ipc::Service>,
        head: PelcoHead<Box<dyn Link>>,
        clock: Arc<dyn Clock>,
        replay: bool,
        track: Option<Tracking>,
        count: Option<u64>,
        chain: Chain,
    ) -> anyhow::Result<Self> {
        let aim = match track.as_ref().and_then(|t| t.aim.clone()) {
            Some(aiming) => Some(Aim {
                other: match aiming.give_way_to {
                    Some(other) => Some(Blindness {
                        poses: bus.subscriber()?,
                        heads: bus.subscriber_at(other.topic(PlatformStateTopic::NAME))?,
                        chains: (chain, other),
                        newest_ns: (None, None),
                        other_turning: false,
                    }),
                    None => None,
                },
                aiming,
                poses: bus.subscriber()?,
                last_pose: None,
                current: None,
                next_decision_ns: 0,
                handovers: 0,
                gave_way: 0,
            }),
            None => None,
        };
        let tracking = match track {
            Some(t) => Some((
                Servo::new(ServoConfig {
                    fx_px: t.fx_px,
                    cx_px: t.cx_px,
                    dps_per_speed: t.pan_speed_dps / 63.0,
                    limits_deg: head.limits(),
                    ..Default::default()
                }),
                bus.subscriber_at(chain.topic(VisionBlobsTopic::NAME))?,
                bus.subscriber()?,
                bus.subscriber()?,
            )),
            None => None,
        };
        Ok(Self {
            state: bus.publisher_at(
                chain.topic(PlatformStateTopic::NAME),
                agvloc_bus::Delivery::Live,
            )?,
            chain,
            head,
            clock,
            tracking,
            aim,
            omega: 0.0,
            pans: std::collections::VecDeque::new(),
            target: None,
            last: None,
            next_ns: 0,
            period_ns: 100_000_000,
            readings: 0,
            count,
            replay,
            latest: None,
            command_errors: 0,
            stopped: false,
        })
    }

    /// The head (its counters, its link).
    pub fn head(&self) -> &PelcoHead<Box<dyn Link>> {
        &self.head
    }

    /// The reading of the last step, if it had one.
    pub fn latest(&self) -> Option<PanReading> {
        self.latest
    }

    /// With hand-over: the target it looks at (none: none in view, or no fresh valid pose
    /// yet) and how many times it turned to another.
    pub fn aimed(&self) -> Option<(Option<u16>, u64)> {
        self.aim.as_ref().map(|a| (a.current, a.handovers))
    }

    /// With hand-over and another camera: the decisions at which it kept its target because
    /// the other camera was blind.
    pub fn gave_way(&self) -> u64 {
        self.aim.as_ref().map_or(0, |a| a.gave_way)
    }

    fn track(&mut self, t: u64, pan: Option<f64>) -> anyhow::Result<()> {
        let Some((servo, blobs, twist, commands)) = self.tracking.as_mut() else {
            return Ok(());
        };
        // The PLC's "start target search" through the gateway (docs/gateway.md).
        while let Some(m) = commands.receive()? {
            if m.payload.command == agvloc_bus::payload::COMMAND_START_SEARCH {
                tracing::warn!(seq = m.payload.sequence, "gateway: target search");
                servo.search();
            }
        }
        let Some(p) = pan else {
            return Ok(());
        };
        self.pans.push_back((t, p));
        while self.pans.len() > 64 {
            self.pans.pop_front();
        }
        // The newest frame's blobs, with the head's angle at its exposure, and the newest yaw
        // rate.
        let mut sighting = None;
        while let Some(m) = blobs.receive()? {
            let k = (m.payload.count as usize).min(m.payload.blobs.len());
            let seen = &m.payload.blobs[..k];
            let sum: f64 = seen.iter().map(|b| f64::from(b.u_px)).sum();
            sighting = Some(Sighting {
                mean_u_px: sum / k.max(1) as f64,
                blobs: k,
                pan_deg_at_exposure: pan_at(&self.pans, m.header.t_event_ns),
                age_s: t.saturating_sub(m.header.t_event_ns) as f64 * 1e-9,
            });
        }
        while let Some(m) = twist.receive()? {
            self.omega = m.payload.omega_radps;
        }
        // With hand-over and a fresh valid pose: the target is chosen and pointed at from the
        // pose (two boards in view do not pull the head between them), through the servo as if
        // the camera saw the target where the pose puts it, so that the head turns smoothly at
        // the bearing's rate (vision interpolates the angle between readings) and keeps its
        // limits; otherwise the servo follows what the camera sees.
        let mut omega = self.omega;
        if let Some(a) = self.aim.as_mut() {
            let limits = self.head.limits();
            if let Some((deg, rate_dps)) = a.point(t, limits)? {
                let (fx, cx) = (servo.config().fx_px, servo.config().cx_px);
                // The target's bearing from the optical axis, as the servo reads a sighting:
                // the way the head can turn within its limits (not across 0°/360°), at most
                // 80° a step.
                let off = (deg - p).to_radians().clamp(-1.4, 1.4);
                sighting = Some(Sighting {
                    mean_u_px: cx - fx * off.tan(),
                    blobs: usize::MAX,
                    pan_deg_at_exposure: Some(p),
                    age_s: 0.0,
                });
                // The servo leads the AGV's rotation by turning against it: the bearing's
                // rate is that lead.
                omega = -rate_dps.to_radians();
            }
        }
        // A command the head does not acknowledge (a lost reply, the head away) is counted
        // and sent again by the servo's next step: not a failure of the node.
        let sent = match servo.update(t, p, sighting, omega) {
            Action::Goto(d) => self.head.goto_deg(d).map(|()| self.target = Some(d)),
            Action::Turn(speed) => self.head.turn(speed).map(|()| self.target = None),
            Action::Hold => Ok(()),
        };
        if let Err(e) = sent {
            self.command_errors += 1;
            tracing::warn!(error = %e, "platform: command not acknowledged");
        }
        Ok(())
    }
}

impl Aim {
    /// Takes the newest fused pose and, from it, decides (every [`AIM_DECIDE_NS`]) which
    /// target to look at: the head's angle for it at host time `t_ns` (the pose carried to
    /// then by its twist) and that angle's rate, deg/s; or `None` (no fresh valid pose, or no
    /// target in view that the head can point at within its soft `limits`).
    fn point(&mut self, t_ns: u64, limits: (f64, f64)) -> anyhow::Result<Option<(f64, f64)>> {
        use agvloc_fusion::handover::{camera_path, choose, head_angle_deg, held_back};
        while let Some(m) = self.poses.receive()? {
            self.last_pose = Some((m.header.t_event_ns, m.payload));
        }
        // Give way only where it helps: the other camera blind, this one seeing.
        let give_way = match self.other.as_mut() {
            Some(b) => {
                let (other_blind, own_sees) = b.judge(t_ns)?;
                other_blind && own_sees
            }
            None => false,
        };
        let Some((t_pose, p)) = self.last_pose else {
            return Ok(None);
        };
        let pose = nalgebra::Vector3::new(p.x_m, p.y_m, p.yaw_rad);
        let twist = agvloc_fusion::kinematics::Twist {
            vx_mps: p.vx_mps,
            vy_mps: p.vy_mps,
            omega_radps: p.omega_radps,
        };
        let finite = pose.iter().all(|v| v.is_finite())
            && [twist.vx_mps, twist.vy_mps, twist.omega_radps]
                .iter()
                .all(|v| v.is_finite() && v.abs() < 100.0);
        if !p.is_valid() || !finite || t_ns.saturating_sub(t_pose) > AIM_POSE_FRESH_NS {
            return Ok(None);
        }
        // The pose now, and 0.1 s on (for the bearing's rate).
        let ahead = |dt_s: f64| {
            agvloc_fusion::motion::propagate(&pose, &twist, dt_s, &nalgebra::Vector3::zeros())
        };
        let age_s = t_ns.saturating_sub(t_pose) as f64 * 1e-9;
        let (now, next) = (ahead(age_s), ahead(age_s + 0.1));
        let a = &self.aiming;
        let head = |t: &agvloc_fusion::handover::Placement, at: &nalgebra::Vector3<f64>| {
            head_angle_deg(t, at, &a.rotation_centre_body_m, a.yaw_offset_rad)
        };
        // Only targets the head can point at, a margin inside its soft limits.
        let reachable: Vec<_> = a
            .targets
            .iter()
            .filter(|t| {
                let d = head(t, &now);
                d >= limits.0 + AIM_LIMIT_MARGIN_DEG && d <= limits.1 - AIM_LIMIT_MARGIN_DEG
            })
            .copied()
            .collect();
        if self
            .current
            .is_some_and(|id| !reachable.iter().any(|t| t.id == id))
        {
            self.next_decision_ns = 0;
        }
        if t_ns >= self.next_decision_ns {
            self.next_decision_ns = t_ns.saturating_add(AIM_DECIDE_NS);
            let path = camera_path(&a.handover, &now, &twist, &a.rotation_centre_body_m);
            let free = choose(&a.handover, &reachable, self.current, &path);
            let chosen = if give_way {
                held_back(&a.handover, &reachable, self.current, &path, free)
            } else {
                free
            };
            if chosen != free {
                self.gave_way += 1;
                tracing::debug!("platform: the other camera is blind; keeping the target");
            }
            if chosen != self.current {
                if let (Some(from), Some(to)) = (self.current, chosen) {
                    self.handovers += 1;
                    tracing::info!(from, to, "platform: hand-over");
                } else if let Some(to) = chosen {
                    tracing::info!(to, "platform: aiming at a target");
                } else {
                    tracing::info!("platform: no target in view; following the blobs");
                }
                self.current = chosen;
            }
        }
        let target = self
            .current
            .and_then(|id| reachable.iter().find(|t| t.id == id));
        Ok(target.map(|t| {
            let (d0, d1) = (head(t, &now), head(t, &next));
            let rate = agvloc_fusion::sr_cdkf::wrap((d1 - d0).to_radians()).to_degrees() / 0.1;
            (d0, rate)
        }))
    }
}

/// The head's angle at `t_ns` from its readings (time ns, degrees, in time order): interpolated
/// between the two around it (the short way round 0°/360°), `None` outside them.
pub fn pan_at(pans: &std::collections::VecDeque<(u64, f64)>, t_ns: u64) -> Option<f64> {
    let k = pans.partition_point(|(t, _)| *t <= t_ns);
    let (&(ta, a), &(tb, b)) = (pans.get(k.checked_sub(1)?)?, pans.get(k)?);
    if tb <= ta {
        return Some(a);
    }
    let f = (t_ns - ta) as f64 / (tb - ta) as f64;
    let d = (b - a + 540.0).rem_euclid(360.0) - 180.0;
    Some((a + f * d).rem_euclid(360.0))
}

impl Node for PlatformNode {
    fn name(&self) -> &'static str {
        self.chain.node("platform")
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        self.latest = None;
        if self.count.is_some_and(|c| self.readings >= c)
            || (self.replay && !self.head.link().connected())
        {
            return Ok(Step::Ended);
        }
        if !self.replay && now_ns < self.next_ns {
            return Ok(Step::Wait(Duration::from_nanos(self.next_ns - now_ns)));
        }
        self.next_ns = now_ns.max(self.next_ns) + self.period_ns;
        if self.next_ns < now_ns {
            self.next_ns = now_ns + self.period_ns; // fell behind: no burst of polls
        }
        let (pan, faults) = match self.head.pan_deg() {
            Ok(p) => (Some(p), 0),
            Err(e) => {
                tracing::warn!(error = %e, "no pan reading");
                (None, 1)
            }
        };
        // The reading's time: when its reply was received (a replay: when it was recorded).
        let t = self.clock.now_ns();
        self.track(t, pan)?;
        if let Some(p) = pan {
            let moving = self.last.is_some_and(|l| (l - p).abs() > 0.005);
            self.state.publish(
                t,
                &PlatformState {
                    angle_deg: p,
                    target_angle_deg: self.target.unwrap_or(p),
                    moving: u32::from(moving),
                    faults,
                },
            )?;
            self.last = Some(p);
            self.readings += 1;
            self.latest = Some(PanReading {
                t_ns: t,
                pan_deg: p,
            });
        }
        Ok(Step::Busy)
    }

    fn counters(&self) -> Counters {
        let s = self.head.stats();
        Counters {
            connected: self.head.link().connected(),
            messages_in: s.positions,
            messages_out: self.readings,
            errors: s.timeouts + s.invalid_replies + s.checksum_errors + self.command_errors,
            last_error_code: 0,
        }
    }

    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        self.leave_still();
        Ok(())
    }
}

impl PlatformNode {
    /// Leaves the head still, not turning after the node is gone (once).
    fn leave_still(&mut self) {
        if self.tracking.is_some() && !self.replay && !self.stopped {
            self.stopped = true;
            if let Err(e) = self.head.stop() {
                tracing::warn!(error = %e, "platform: stop not acknowledged");
            }
        }
    }
}

impl Drop for PlatformNode {
    /// A node dropped without finishing (a panic in a step) still stops the head.
    fn drop(&mut self) {
        self.leave_still();
    }
}

/// A device silent for this long is reported as away (`fault`), ns: the IMU sends at 60 Hz,
/// the PLC at 10 Hz.
pub const SILENT_NS: u64 = 1_000_000_000;

/// Whether a device has gone quiet: nothing received for `limit_ns` of the host time the
/// node is stepped with (from its first step).
#[derive(Debug, Clone, Copy)]
pub struct Quiet {
    limit_ns: u64,
    last_ns: Option<u64>,
    silent: bool,
}

impl Quiet {
    /// Quiet after `limit_ns` without anything.
    pub fn new(limit_ns: u64) -> Self {
        Self {
            limit_ns,
            last_ns: None,
            silent: false,
        }
    }

    /// A step at `now_ns`; `got`: something came.
    pub fn observe(&mut self, now_ns: u64, got: bool) {
        let last = *self.last_ns.get_or_insert(now_ns);
        if got {
            self.last_ns = Some(now_ns);
        }
        self.silent = !got && now_ns.saturating_sub(last) > self.limit_ns;
    }

    /// Whether it is quiet now.
    pub fn silent(&self) -> bool {
        self.silent
    }
}

/// The IMU node: samples in, `imu/sample` out, stamped by the driver from the clock of its
/// link's reception times.
pub struct ImuNode {
    quiet: Quiet,
    imu: XbusImu<Box<dyn Link>>,
    samples: Publisher<ipc::Service, ImuSampleTopic>,
    batch: Vec<ImuReading>,
    published: u64,
    count: Option<u64>,
    replay: bool,
}

impl ImuNode {
    /// The node on `bus` around a started driver; it ends after `count` samples.
    pub fn new(
        bus: &Bus<ipc::Service>,
        imu: XbusImu<Box<dyn Link>>,
        replay: bool,
        count: Option<u64>,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            quiet: Quiet::new(SILENT_NS),
            samples: bus.publisher()?,
            imu,
            batch: Vec::new(),
            published: 0,
            count,
            replay,
        })
    }

    /// The driver (its counters, its link).
    pub fn imu(&self) -> &XbusImu<Box<dyn Link>> {
        &self.imu
    }

    /// The driver, the node done with.
    pub fn into_imu(self) -> XbusImu<Box<dyn Link>> {
        self.imu
    }

    /// The samples of the last step.
    pub fn batch(&self) -> &[ImuReading] {
        &self.batch
    }
}

impl Node for ImuNode {
    fn name(&self) -> &'static str {
        "imu"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        self.batch.clear();
        if self.count.is_some_and(|c| self.published >= c) {
            return Ok(Step::Ended);
        }
        self.imu.poll(Duration::from_millis(100), &mut self.batch)?;
        if let Some(c) = self.count {
            let room = usize::try_from(c.saturating_sub(self.published)).unwrap_or(usize::MAX);
            self.batch.truncate(room);
        }
        if self.replay && !self.imu.link().connected() && self.batch.is_empty() {
            return Ok(Step::Ended); // the end of the recording
        }
        for r in &self.batch {
            self.samples.publish(r.t_event_ns, &r.to_payload())?;
            self.published += 1;
        }
        self.quiet.observe(now_ns, !self.batch.is_empty());
        Ok(if self.batch.is_empty() {
            Step::Idle
        } else {
            Step::Busy
        })
    }

    fn counters(&self) -> Counters {
        let s = self.imu.stats();
        Counters {
            // A device that is there but sends nothing is as good as away.
            connected: self.imu.link().connected() && !self.quiet.silent(),
            messages_in: s.samples,
            messages_out: self.published,
            errors: s.checksum + s.gaps + s.duplicates + s.invalid,
            last_error_code: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_heads_angle_at_an_exposure_is_interpolated_the_short_way_round() {
        let pans: std::collections::VecDeque<(u64, f64)> =
            [(0, 359.0), (100, 1.0), (200, 5.0)].into_iter().collect();
        assert_eq!(super::pan_at(&pans, 50), Some(0.0));
        assert_eq!(super::pan_at(&pans, 150), Some(3.0));
        assert_eq!(super::pan_at(&pans, 100), Some(1.0));
        // Outside the readings: not known.
        assert_eq!(super::pan_at(&pans, 250), None);
        assert_eq!(super::pan_at(&std::collections::VecDeque::new(), 0), None);
    }
}

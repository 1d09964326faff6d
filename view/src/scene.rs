//! The bus, as Foxglove sees it: every agvloc message turned into Foxglove's well-known
//! schemas on the channels of docs/live-view.md, logged into a Foxglove [`Context`] (whose
//! sinks are a WebSocket server live, an MCAP file in an export).
//!
//! Times: every message carries its physical time (`t_event_ns`: exposure, sample) in its
//! `timestamp`, and is logged at its bus publish time, both on the host's monotonic clock plus
//! [`Scene::new`]'s `offset_ns` (live: the Unix time of the monotonic clock's zero, so that
//! Foxglove shows wall-clock times; an export keeps the recording's clock, offset 0).
//!
//! Every number sent is finite: a pose that is not (or not valid) is not drawn, and the
//! numeric channels carry `null` with `valid: false`.

use crate::geometry::{self, Frame};
use crate::image::{annotate, ImageOptions};
use agvloc_bus::payload::*;
use agvloc_bus::topic::*;
use agvloc_fusion::camera::Camera;
use agvloc_fusion::target::{Target, TargetSet};
use agvloc_fusion::vision::Calibration;
use foxglove::messages::{
    line_primitive, log, CameraCalibration, Color, CompressedImage, CubePrimitive,
    CylinderPrimitive, Duration, FrameTransform, FrameTransforms, ImageAnnotations, LinePrimitive,
    Log, Point3, Pose, PoseInFrame, PosesInFrame, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use foxglove::{Channel, Context, RawChannel, Schema};
use nalgebra::UnitQuaternion;
use serde_json::{json, Map, Value};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;

/// The Foxglove channels, by topic (docs/live-view.md lists them with their schemas).
pub mod topics {
    /// `fusion/pose` (or a simulation's `sim/agvloc`): the AGV's control centre, `PoseInFrame`.
    pub const FUSION_POSE: &str = "/fusion/pose";
    /// `vision/pose`: the rotation centre from one frame, `PoseInFrame`.
    pub const VISION_POSE: &str = "/vision/pose";
    /// A simulation's ground truth, `PoseInFrame`.
    pub const TRUTH_POSE: &str = "/truth/pose";
    /// The fused trajectory, `PosesInFrame`.
    pub const TRAJECTORY: &str = "/fusion/trajectory";
    /// The true trajectory, `PosesInFrame`.
    pub const TRUTH_TRAJECTORY: &str = "/truth/trajectory";
    /// world → agv → platform → camera, `FrameTransforms`.
    pub const TF: &str = "/tf";
    /// The AGV's outline, the target and its LEDs, the camera's field of view, `SceneUpdate`.
    pub const SCENE: &str = "/scene";
    /// The covariance ellipses of `fusion/pose` and `vision/pose`, `SceneUpdate`.
    pub const COVARIANCE: &str = "/covariance";
    /// The camera frame, small, `CompressedImage` (JPEG).
    pub const IMAGE: &str = "/camera/image";
    /// Blobs, LED ids and reprojected LEDs on it, `ImageAnnotations`.
    pub const ANNOTATIONS: &str = "/camera/annotations";
    /// The small image's intrinsics, `CameraCalibration`.
    pub const CALIBRATION: &str = "/camera/calibration";
    /// Node health and state changes, `Log`.
    pub const LOG: &str = "/log";
    /// Numbers of each fused pose (σ, age, latency, error against truth), JSON.
    pub const FUSION_STATS: &str = "/fusion/stats";
    /// Numbers of each vision pose (σ, LEDs, reprojection, range, latency), JSON.
    pub const VISION_STATS: &str = "/vision/stats";
    /// The platform's angle and faults, JSON.
    pub const PLATFORM_STATS: &str = "/platform/stats";
    /// The back camera's frame (`back/camera/frame`), small, `CompressedImage`; with a back
    /// chain in the scene's config ([`super::SceneConfig::back`]).
    pub const BACK_IMAGE: &str = "/back/camera/image";
    /// Blobs, LED ids and reprojected LEDs on the back camera's image, `ImageAnnotations`.
    pub const BACK_ANNOTATIONS: &str = "/back/camera/annotations";
    /// The back camera's small image's intrinsics, `CameraCalibration`.
    pub const BACK_CALIBRATION: &str = "/back/camera/calibration";
    /// The back platform's angle and faults (`back/platform/state`), JSON.
    pub const BACK_PLATFORM_STATS: &str = "/back/platform/stats";
    /// Message rates per bus topic and what the view lost or could not show, JSON, 1 Hz.
    pub const RATES: &str = "/rates";
    /// Every node's last `health` report, JSON, 1 Hz (for a client that joins late; the
    /// changes are in `/log` as they happen).
    pub const HEALTH: &str = "/health";
}

/// What the view draws the system from.
#[derive(Debug, Clone)]
pub struct SceneConfig {
    /// The camera's intrinsics (the field of view; the image's calibration).
    pub camera: Camera,
    /// The targets (LEDs in the world; one, id 1, for a `target.toml`).
    pub targets: TargetSet,
    /// The vision calibration (rotation centre in the camera, yaw offset).
    pub calibration: Calibration,
    /// The rotation centre on the AGV, m (forward, left of the control centre).
    pub rotation_centre_body_m: [f64; 2],
    /// The AGV's outline, m (length, width), centred on the control centre.
    pub agv_size_m: [f64; 2],
    /// The most fused poses sent per second, with their transforms, ellipses and stats (each is
    /// still used for the trajectory).
    pub pose_hz: f64,
    /// Camera images sent per second (0: none).
    pub image_hz: f64,
    /// How images are made small.
    pub image: ImageOptions,
    /// Covariance ellipses are drawn this many times larger than 1 σ (millimetres do not show
    /// on a 5.7 m AGV).
    pub ellipse_scale: f64,
    /// Seconds of trajectory kept.
    pub trail_s: f64,
    /// The second (back) camera chain, if the AGV has one: drawn beside the front one, its
    /// images and platform on channels of their own (docs/live-view.md).
    pub back: Option<ChainView>,
}

/// What the view draws one camera chain with: the front one's are [`SceneConfig`]'s own
/// fields, the back one's [`SceneConfig::back`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainView {
    /// The camera's intrinsics.
    pub camera: Camera,
    /// Its vision calibration (rotation centre in the camera, yaw offset).
    pub calibration: Calibration,
    /// Its rotation centre on the AGV, m (forward, left of the control centre).
    pub rotation_centre_body_m: [f64; 2],
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            camera: Camera::default(),
            targets: TargetSet::single(Target::default()),
            calibration: Calibration::default(),
            rotation_centre_body_m: [2.83, 0.0],
            agv_size_m: [5.660, 1.835],
            pose_hz: 20.0,
            image_hz: 2.0,
            image: ImageOptions::default(),
            ellipse_scale: 100.0,
            trail_s: 120.0,
            back: None,
        }
    }
}

impl SceneConfig {
    /// Checks the numbers a user may give; the error names the one that is wrong.
    pub fn check(&self) -> Result<(), String> {
        let within = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(format!("{name} = {v}: wants {lo}..{hi}"))
            }
        };
        within("pose rate (Hz)", self.pose_hz, 0.1, 1000.0)?;
        within("image rate (Hz)", self.image_hz, 0.0, 30.0)?;
        within(
            "image width (px)",
            self.image.max_width_px as f64,
            16.0,
            4096.0,
        )?;
        within("JPEG quality", self.image.jpeg_quality as f64, 1.0, 100.0)?;
        within("ellipse scale", self.ellipse_scale, 1.0, 10_000.0)?;
        within("trajectory (s)", self.trail_s, 0.0, 3600.0)?;
        for (name, v) in [
            ("AGV length (m)", self.agv_size_m[0]),
            ("AGV width (m)", self.agv_size_m[1]),
        ] {
            within(name, v, 0.1, 50.0)?;
        }
        for (chain, c) in self.chains() {
            for (axis, v) in ["x", "y"].into_iter().zip(c.rotation_centre_body_m) {
                within(
                    &format!("{chain:?} rotation centre {axis} (m)").to_lowercase(),
                    v,
                    -50.0,
                    50.0,
                )?;
            }
        }
        Ok(())
    }

    /// What `chain` is drawn with: its camera, calibration and rotation centre on the AGV;
    /// `None` for a back chain the config has not.
    pub fn chain(&self, chain: Chain) -> Option<ChainView> {
        match chain {
            Chain::Front => Some(ChainView {
                camera: self.camera,
                calibration: self.calibration,
                rotation_centre_body_m: self.rotation_centre_body_m,
            }),
            Chain::Back => self.back,
        }
    }

    /// The chains it draws, front first, each with what it is drawn with.
    pub fn chains(&self) -> impl Iterator<Item = (Chain, ChainView)> + '_ {
        Chain::ALL
            .into_iter()
            .filter_map(|c| self.chain(c).map(|v| (c, v)))
    }
}

/// The Foxglove frames of a chain's platform and camera: `platform`, `camera` for the front
/// one, `back_platform`, `back_camera` for the back one.
pub fn frame_ids(chain: Chain) -> (&'static str, &'static str) {
    match chain {
        Chain::Front => ("platform", "camera"),
        Chain::Back => ("back_platform", "back_camera"),
    }
}

/// The foxglove time of a monotonic time plus the offset.
fn stamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

fn vec3(v: &nalgebra::Vector3<f64>) -> Option<Vector3> {
    Some(Vector3 {
        x: v[0],
        y: v[1],
        z: v[2],
    })
}

fn quat(q: &UnitQuaternion<f64>) -> Option<Quaternion> {
    Some(Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    })
}

fn pose_of(f: &Frame) -> Option<Pose> {
    Some(Pose {
        position: vec3(&f.translation),
        orientation: quat(&f.rotation),
    })
}

/// A pose in the `world` frame at `ts`.
fn in_world(ts: Timestamp, f: &Frame) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(ts),
        frame_id: "world".into(),
        pose: pose_of(f),
    }
}

/// One message of a JSON channel, logged at `log_at`.
fn log_json(ch: &RawChannel, v: &Value, log_at: u64) {
    ch.log_with_meta(
        v.to_string().as_bytes(),
        foxglove::PartialMetadata::with_log_time(log_at),
    );
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn point(v: &nalgebra::Vector3<f64>) -> Point3 {
    Point3 {
        x: v[0],
        y: v[1],
        z: v[2],
    }
}

/// A number for JSON: `null` unless finite.
fn num(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    title: &str,
    properties: Value,
) -> Result<Arc<RawChannel>, crate::ViewError> {
    let schema = json!({
        "title": title,
        "type": "object",
        "properties": properties,
    });
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(
            title,
            "jsonschema",
            schema.to_string().into_bytes(),
        ))
        .build_raw()
        .map_err(|e| crate::ViewError::foxglove(format!("channel {topic}"), e))
}

/// A JSON Schema's properties: `numbers` (a number, or `null` when not finite) and `typed`
/// (name, JSON type).
fn properties(numbers: &[&str], typed: &[(&str, &str)]) -> Value {
    let mut m = Map::new();
    for n in numbers {
        m.insert((*n).into(), json!({"type": ["number", "null"]}));
    }
    for (n, t) in typed {
        m.insert((*n).into(), json!({ "type": t }));
    }
    Value::Object(m)
}

/// Per-topic message counting: rate and gaps in sequence numbers.
#[derive(Debug, Clone, Copy, Default)]
struct Count {
    in_window: u64,
    total: u64,
    lost: u64,
    last_seq: Option<u64>,
}

/// What the view has sent and what it could not.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SceneStats {
    /// Bus messages taken in, per topic.
    pub messages_in: BTreeMap<String, u64>,
    /// Messages the view's subscribers lost (gaps in sequence numbers), per topic.
    pub lost: BTreeMap<String, u64>,
    /// Images sent.
    pub images: u64,
    /// Their JPEG bytes.
    pub image_bytes: u64,
    /// Frames that could not be shown (wrong size, unknown format).
    pub bad_frames: u64,
    /// Messages of topics the view does not draw (raw device traffic), per topic.
    pub not_shown: BTreeMap<String, u64>,
    /// Messages that did not decode, per topic.
    pub undecodable: BTreeMap<String, u64>,
}

struct Channels {
    fusion_pose: Channel<PoseInFrame>,
    vision_pose: Channel<PoseInFrame>,
    trajectory: Channel<PosesInFrame>,
    tf: Channel<FrameTransforms>,
    scene: Channel<SceneUpdate>,
    covariance: Channel<SceneUpdate>,
    /// The front chain's image and platform, then the back one's (with a back chain).
    chains: Vec<ChainChannels>,
    log: Channel<Log>,
    fusion_stats: Arc<RawChannel>,
    vision_stats: Arc<RawChannel>,
    rates: Arc<RawChannel>,
    health: Arc<RawChannel>,
    truth_pose: Option<Channel<PoseInFrame>>,
    truth_trajectory: Option<Channel<PosesInFrame>>,
}

/// One camera chain's channels.
struct ChainChannels {
    image: Channel<CompressedImage>,
    annotations: Channel<ImageAnnotations>,
    calibration: Channel<CameraCalibration>,
    platform_stats: Arc<RawChannel>,
}

impl ChainChannels {
    fn new(
        ctx: &Arc<Context>,
        chain: Chain,
        platform_props: Value,
    ) -> Result<Self, crate::ViewError> {
        let (image, annotations, calibration, platform, schema) = match chain {
            Chain::Front => (
                topics::IMAGE,
                topics::ANNOTATIONS,
                topics::CALIBRATION,
                topics::PLATFORM_STATS,
                "agvloc.view.PlatformStats",
            ),
            Chain::Back => (
                topics::BACK_IMAGE,
                topics::BACK_ANNOTATIONS,
                topics::BACK_CALIBRATION,
                topics::BACK_PLATFORM_STATS,
                "agvloc.view.BackPlatformStats",
            ),
        };
        Ok(Self {
            image: ctx.channel_builder(image).build(),
            annotations: ctx.channel_builder(annotations).build(),
            calibration: ctx.channel_builder(calibration).build(),
            platform_stats: json_channel(ctx, platform, schema, platform_props)?,
        })
    }
}

/// The converter: feed it bus messages in publish-time order; it logs Foxglove messages.
pub struct Scene {
    ctx: Arc<Context>,
    config: SceneConfig,
    offset_ns: u64,
    ch: Channels,
    counts: BTreeMap<&'static str, Count>,
    stats: SceneStats,
    last_pose_sent_ns: Option<u64>,
    last_state: Option<u32>,
    health: BTreeMap<String, (u32, u32)>,
    last_health: BTreeMap<String, (u64, Health)>,
    trail: VecDeque<(u64, [f64; 3])>,
    truth_trail: VecDeque<(u64, [f64; 3])>,
    truth: VecDeque<(u64, [f64; 3])>,
    pending_stats: VecDeque<(u64, Option<[f64; 3]>, Value)>,
    /// Per chain (front, back): the last image's time.
    last_image_ns: [Option<u64>; 2],
    last_tick_ns: Option<u64>,
    last_log_ns: u64,
    platform_z_m: f64,
}

const SEC: u64 = 1_000_000_000;
/// One pose of a trajectory per this much time: 0.5 s (the AGV drives at walking pace; the
/// whole trajectory is sent once a second, so its spacing bounds its bandwidth).
const TRAIL_STEP_NS: u64 = SEC / 2;

impl Scene {
    /// A scene logging into `ctx`; `offset_ns` is added to every time (module docs).
    pub fn new(
        ctx: &Arc<Context>,
        config: SceneConfig,
        offset_ns: u64,
    ) -> Result<Self, crate::ViewError> {
        let sigma = ["sigma_x_mm", "sigma_y_mm", "sigma_yaw_deg"];
        let fusion_props = properties(
            &[
                sigma[0],
                sigma[1],
                sigma[2],
                "x_m",
                "y_m",
                "yaw_deg",
                "vx_mps",
                "vy_mps",
                "omega_dps",
                "age_of_last_fix_ms",
                "latency_ms",
                "error_x_mm",
                "error_y_mm",
                "error_mm",
                "error_yaw_deg",
            ],
            &[
                ("state", "integer"),
                ("state_name", "string"),
                ("valid", "boolean"),
                ("leds_used", "integer"),
                ("seq", "integer"),
                ("t_event_ns", "integer"),
            ],
        );
        let vision_props = properties(
            &[
                sigma[0],
                sigma[1],
                sigma[2],
                "x_m",
                "y_m",
                "yaw_deg",
                "reprojection_rms_px",
                "range_m",
                "latency_ms",
            ],
            &[
                ("valid", "boolean"),
                ("leds_used", "integer"),
                ("frame_seq", "integer"),
                ("target_id", "integer"),
                ("camera_id", "integer"),
            ],
        );
        let platform_props = properties(
            &["angle_deg", "target_angle_deg"],
            &[("moving", "integer"), ("faults", "integer")],
        );
        let ch = Channels {
            fusion_pose: ctx.channel_builder(topics::FUSION_POSE).build(),
            vision_pose: ctx.channel_builder(topics::VISION_POSE).build(),
            trajectory: ctx.channel_builder(topics::TRAJECTORY).build(),
            tf: ctx.channel_builder(topics::TF).build(),
            scene: ctx.channel_builder(topics::SCENE).build(),
            covariance: ctx.channel_builder(topics::COVARIANCE).build(),
            chains: config
                .chains()
                .map(|(c, _)| ChainChannels::new(ctx, c, platform_props.clone()))
                .collect::<Result<_, _>>()?,
            log: ctx.channel_builder(topics::LOG).build(),
            fusion_stats: json_channel(
                ctx,
                topics::FUSION_STATS,
                "agvloc.view.FusionStats",
                fusion_props,
            )?,
            vision_stats: json_channel(
                ctx,
                topics::VISION_STATS,
                "agvloc.view.VisionStats",
                vision_props,
            )?,
            rates: json_channel(ctx, topics::RATES, "agvloc.view.Rates", rates_schema())?,
            health: json_channel(
                ctx,
                topics::HEALTH,
                "agvloc.view.Health",
                json!({
                    "nodes": {"type": "object", "description": "per node: status (ok, degraded, fault), status_code, last_error_code, errors, messages_in, messages_out, age_s (of its last report)",
                              "additionalProperties": {"type": "object"}}
                }),
            )?,
            truth_pose: None,
            truth_trajectory: None,
        };
        let platform_z_m = config.targets.targets()[0].centre_m[2];
        Ok(Self {
            ctx: ctx.clone(),
            config,
            offset_ns,
            ch,
            counts: BTreeMap::new(),
            stats: SceneStats::default(),
            last_pose_sent_ns: None,
            last_state: None,
            health: BTreeMap::new(),
            last_health: BTreeMap::new(),
            trail: VecDeque::new(),
            truth_trail: VecDeque::new(),
            truth: VecDeque::new(),
            pending_stats: VecDeque::new(),
            last_image_ns: [None; 2],
            last_tick_ns: None,
            last_log_ns: 0,
            platform_z_m,
        })
    }

    /// The JSON channels' topics and JSON Schemas (what a plot's message path may name).
    pub fn json_schemas(&self) -> Vec<(String, Value)> {
        let c = &self.ch;
        [&c.fusion_stats, &c.vision_stats]
            .into_iter()
            .chain(c.chains.iter().map(|k| &k.platform_stats))
            .chain([&c.rates, &c.health])
            .map(|ch| {
                let schema = ch
                    .schema()
                    .and_then(|s| serde_json::from_slice(&s.data).ok())
                    .unwrap_or(Value::Null);
                (ch.topic().to_owned(), schema)
            })
            .collect()
    }

    /// What was sent and lost so far.
    pub fn stats(&self) -> SceneStats {
        let mut s = self.stats.clone();
        for (t, c) in &self.counts {
            s.messages_in.insert((*t).into(), c.total);
            s.lost.insert((*t).into(), c.lost);
        }
        s
    }

    fn t(&self, ns: u64) -> Timestamp {
        stamp(ns.saturating_add(self.offset_ns))
    }

    fn at(&self, ns: u64) -> u64 {
        ns.saturating_add(self.offset_ns)
    }

    fn count(&mut self, topic: &'static str, seq: u64) {
        let c = self.counts.entry(topic).or_default();
        c.in_window += 1;
        c.total += 1;
        // A step back is a publisher that started again, not a loss.
        if !sequence_per_publisher(topic) {
            if let Some(last) = c.last_seq {
                if seq > last.saturating_add(1) {
                    c.lost = c.lost.saturating_add(seq - last - 1);
                }
            }
        }
        c.last_seq = Some(seq);
    }

    fn log(&mut self, log_ns: u64, level: log::Level, name: &str, message: String) {
        self.log_at(log_ns, log_ns, level, name, message);
    }

    /// A `Log` of what happened at `t_ns`, logged at `log_ns`.
    fn log_at(&mut self, t_ns: u64, log_ns: u64, level: log::Level, name: &str, message: String) {
        let msg = Log {
            timestamp: Some(self.t(t_ns)),
            level: level as i32,
            message,
            name: name.into(),
            ..Default::default()
        };
        self.ch.log.log_with_time(&msg, self.at(log_ns));
    }

    /// One message in its recorded form (an MCAP message's data; docs/recording.md), logged
    /// at `log_ns`. A simulation's `sim/agvloc` is shown as `fusion/pose`; `sim/truth` is the
    /// ground truth (JSON). Raw device traffic is counted, not shown.
    pub fn wire(&mut self, topic: &str, bytes: &[u8], log_ns: u64) {
        let bad = |s: &mut Self, e: String| {
            *s.stats.undecodable.entry(topic.to_owned()).or_default() += 1;
            tracing::debug!("{topic}: {e}");
        };
        let fixed = |s: &mut Self, r: Result<(), agvloc_bus::wire::WireError>| {
            if let Err(e) = r {
                bad(s, e.to_string());
            }
        };
        use agvloc_bus::dynamic::{decode, decode_slice};
        match topic {
            FusionPoseTopic::NAME | "sim/agvloc" => {
                let r = decode::<FusionPoseTopic>(bytes).map(|(h, p)| self.fusion(&h, &p, log_ns));
                fixed(self, r)
            }
            VisionPoseTopic::NAME => {
                let r = decode::<VisionPoseTopic>(bytes).map(|(h, p)| self.vision(&h, &p, log_ns));
                fixed(self, r)
            }
            PlatformStateTopic::NAME => {
                let r = decode::<PlatformStateTopic>(bytes)
                    .map(|(h, p)| self.platform(Chain::Front, &h, &p, log_ns));
                fixed(self, r)
            }
            // The back chain's, where the config has one (otherwise only counted, below).
            t if t == Chain::Back.topic(PlatformStateTopic::NAME) && self.config.back.is_some() => {
                let r = decode::<PlatformStateTopic>(bytes)
                    .map(|(h, p)| self.platform(Chain::Back, &h, &p, log_ns));
                fixed(self, r)
            }
            t if t == Chain::Back.topic(CameraFrameTopic::NAME) && self.config.back.is_some() => {
                match decode_slice::<CameraFrameTopic>(bytes) {
                    Ok((h, pixels)) => self.frame(Chain::Back, &h, pixels, log_ns),
                    Err(e) => bad(self, e.to_string()),
                }
            }
            HealthTopic::NAME => {
                let r = decode::<HealthTopic>(bytes).map(|(h, p)| self.health(&h, &p, log_ns));
                fixed(self, r)
            }
            CameraFrameTopic::NAME => match decode_slice::<CameraFrameTopic>(bytes) {
                Ok((h, pixels)) => self.frame(Chain::Front, &h, pixels, log_ns),
                Err(e) => bad(self, e.to_string()),
            },
            LogTopic::NAME => match decode_slice::<LogTopic>(bytes) {
                Ok((h, text)) => self.log_line(&h, text, log_ns),
                Err(e) => bad(self, e.to_string()),
            },
            "sim/truth" => match serde_json::from_slice::<Value>(bytes) {
                Ok(v) => {
                    let f = |k: &str| v.get(k).and_then(Value::as_f64);
                    match (
                        v.get("t_ns").and_then(Value::as_u64),
                        f("x_m"),
                        f("y_m"),
                        f("yaw_rad"),
                    ) {
                        (Some(t), Some(x), Some(y), Some(yaw)) => {
                            self.truth(t, [x, y, yaw], log_ns)
                        }
                        _ => bad(self, "not an agvloc.SimTruth".into()),
                    }
                }
                Err(e) => bad(self, e.to_string()),
            },
            other => {
                // Topics that are only counted: their rate is what the view shows of them.
                if let Ok(name) = agvloc_bus::dynamic::topic_name(other) {
                    if !agvloc_bus::topic::base_topic(name).starts_with("raw/") {
                        let seq = bytes
                            .get(..8)
                            .and_then(|b| b.try_into().ok())
                            .map(u64::from_le_bytes)
                            .unwrap_or(0);
                        self.count(name, seq);
                        return;
                    }
                }
                *self.stats.not_shown.entry(other.to_owned()).or_default() += 1;
            }
        }
    }

    /// A line of `log`: a `Log` of its node at its own time, with the lines its process lost
    /// before it said first.
    pub fn log_line(&mut self, h: &LogHeader, text: &[u8], log_ns: u64) {
        self.count(LogTopic::NAME, h.msg.seq);
        let level = match h.level {
            LOG_DEBUG => log::Level::Debug,
            LOG_INFO => log::Level::Info,
            LOG_WARN => log::Level::Warning,
            LOG_ERROR => log::Level::Error,
            _ => log::Level::Unknown,
        };
        let node = h.node_name();
        if h.dropped_before > 0 {
            let lost = format!(
                "{} log lines were lost before this line of {node} (a full queue or a failed publish)",
                h.dropped_before
            );
            self.log(log_ns, log::Level::Warning, "log", lost);
        }
        let text = String::from_utf8_lossy(text).into_owned();
        self.log_at(h.msg.t_event_ns, log_ns, level, &node, text);
    }

    /// A `fusion/pose`.
    pub fn fusion(&mut self, h: &MsgHeader, p: &FusionPose, log_ns: u64) {
        self.count(FusionPoseTopic::NAME, h.seq);
        if self.last_state != Some(p.state) {
            let level = match p.state {
                STATE_TRACKING => log::Level::Info,
                STATE_INITIALISING | STATE_DEAD_RECKONING => log::Level::Warning,
                _ => log::Level::Error,
            };
            let was = self.last_state.map_or("none", state_name);
            self.log(
                log_ns,
                level,
                "fusion",
                format!("state {} (was {was})", state_name(p.state)),
            );
            self.last_state = Some(p.state);
        }
        let finite = [p.x_m, p.y_m, p.yaw_rad].iter().all(|v| v.is_finite());
        let valid = p.is_valid() && finite;
        let xyz = [p.x_m, p.y_m, p.yaw_rad];
        if valid {
            if self.trail.back().is_some_and(|(t, _)| *t > h.t_event_ns) {
                self.trail.clear();
            }
            let keep = self
                .trail
                .back()
                .is_none_or(|(t, _)| h.t_event_ns >= t.saturating_add(TRAIL_STEP_NS));
            if keep {
                self.trail.push_back((h.t_event_ns, xyz));
            }
            let horizon = (self.config.trail_s * 1e9) as u64;
            while self
                .trail
                .front()
                .is_some_and(|(t, _)| t.saturating_add(horizon) < h.t_event_ns)
            {
                self.trail.pop_front();
            }
        }
        let period = (1e9 / self.config.pose_hz) as u64;
        if self
            .last_pose_sent_ns
            .is_some_and(|t| h.t_event_ns < t.saturating_add(period) && h.t_event_ns >= t)
        {
            return;
        }
        self.last_pose_sent_ns = Some(h.t_event_ns);
        let ts = self.t(h.t_event_ns);
        let log_at = self.at(log_ns);
        if valid {
            let world_agv = Frame::planar(p.x_m, p.y_m, 0.0, p.yaw_rad);
            self.ch
                .fusion_pose
                .log_with_time(&in_world(ts, &world_agv), log_at);
            self.ch.tf.log_with_time(
                &FrameTransforms {
                    transforms: vec![transform(ts, "world", "agv", &world_agv)],
                },
                log_at,
            );
            self.ellipse(
                ts,
                log_at,
                "fusion",
                [p.x_m, p.y_m],
                &p.covariance,
                rgba(0.2, 0.6, 1.0, 0.5),
            );
        }
        let v = json!({
            "seq": h.seq,
            "t_event_ns": h.t_event_ns,
            "state": p.state,
            "state_name": state_name(p.state),
            "valid": valid,
            "x_m": num(p.x_m), "y_m": num(p.y_m), "yaw_deg": num(p.yaw_rad.to_degrees()),
            "sigma_x_mm": num(geometry::sd(&p.covariance, 0) * 1e3),
            "sigma_y_mm": num(geometry::sd(&p.covariance, 1) * 1e3),
            "sigma_yaw_deg": num(geometry::sd(&p.covariance, 2).to_degrees()),
            "vx_mps": num(p.vx_mps), "vy_mps": num(p.vy_mps), "omega_dps": num(p.omega_radps.to_degrees()),
            "age_of_last_fix_ms": if p.age_of_last_fix_ns == u64::MAX { Value::Null } else { num(p.age_of_last_fix_ns as f64 / 1e6) },
            "latency_ms": num(h.t_publish_ns as f64 / 1e6 - h.t_event_ns as f64 / 1e6),
            "leds_used": p.leds_used,
        });
        // With a ground truth, the stats wait until it covers the pose's time (the truth of
        // a simulation is written at its own time, a little after the pose it scores).
        self.pending_stats
            .push_back((h.t_event_ns, if finite { Some(xyz) } else { None }, v));
        if self.truth.is_empty() {
            self.flush_stats(u64::MAX, log_ns);
        } else {
            // The truth covers the pose's time, or has stopped: 2 s is longer than any gap
            // between a pose and its truth in a simulation's recording.
            let upto = self.truth.back().map_or(0, |t| t.0);
            self.flush_stats(upto.max(h.t_event_ns.saturating_sub(2 * SEC)), log_ns);
        }
    }

    /// Sends the fusion stats whose time the truth covers (`upto`), with their errors.
    fn flush_stats(&mut self, upto: u64, log_ns: u64) {
        let log_at = self.at(log_ns);
        while self.pending_stats.front().is_some_and(|p| p.0 <= upto) {
            let Some((t, xyz, mut v)) = self.pending_stats.pop_front() else {
                break;
            };
            let (ex, ey, eyaw) = match (self.truth_at(t), xyz) {
                (Some(tr), Some(p)) => (
                    (p[0] - tr[0]) * 1e3,
                    (p[1] - tr[1]) * 1e3,
                    agvloc_fusion::sr_cdkf::wrap(p[2] - tr[2]).to_degrees(),
                ),
                _ => (f64::NAN, f64::NAN, f64::NAN),
            };
            if let Value::Object(m) = &mut v {
                m.insert("error_x_mm".into(), num(ex));
                m.insert("error_y_mm".into(), num(ey));
                m.insert("error_mm".into(), num(ex.hypot(ey)));
                m.insert("error_yaw_deg".into(), num(eyaw));
            }
            log_json(&self.ch.fusion_stats, &v, log_at);
        }
    }

    /// Sends what still waits for a truth that will not come (the end of a recording).
    pub fn finish(&mut self, log_ns: u64) {
        self.flush_stats(u64::MAX, log_ns);
    }

    fn ellipse(
        &mut self,
        ts: Timestamp,
        log_at: u64,
        id: &str,
        xy: [f64; 2],
        covariance: &[f64; 9],
        color: Option<Color>,
    ) {
        let Some(e) = geometry::ellipse(covariance) else {
            return;
        };
        let k = self.config.ellipse_scale;
        let f = Frame::planar(xy[0], xy[1], 0.02, e.angle_rad);
        let entity = SceneEntity {
            timestamp: Some(ts),
            frame_id: "world".into(),
            id: id.into(),
            lifetime: Some(Duration::new(2, 0)),
            metadata: vec![foxglove::messages::KeyValuePair {
                key: "drawn".into(),
                value: format!("1 sigma x {k}"),
            }],
            cylinders: vec![CylinderPrimitive {
                pose: pose_of(&f),
                size: Some(Vector3 {
                    x: (2.0 * k * e.major_m).max(1e-3),
                    y: (2.0 * k * e.minor_m).max(1e-3),
                    z: 0.01,
                }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color,
            }],
            ..Default::default()
        };
        self.ch.covariance.log_with_time(
            &SceneUpdate {
                entities: vec![entity],
                ..Default::default()
            },
            log_at,
        );
    }

    /// A `vision/pose`.
    pub fn vision(&mut self, h: &MsgHeader, p: &VisionPose, log_ns: u64) {
        // Each camera's vision publishes its own sequence: counted apart.
        let stream = if p.camera_id == Chain::Back.camera_id() {
            BACK_VISION_POSE
        } else {
            VisionPoseTopic::NAME
        };
        self.count(stream, h.seq);
        let finite = [p.x_m, p.y_m, p.yaw_rad].iter().all(|v| v.is_finite());
        let ts = self.t(h.t_event_ns);
        let log_at = self.at(log_ns);
        if finite {
            let f = Frame::planar(p.x_m, p.y_m, 0.0, p.yaw_rad);
            self.ch.vision_pose.log_with_time(&in_world(ts, &f), log_at);
            self.ellipse(
                ts,
                log_at,
                "vision",
                [p.x_m, p.y_m],
                &p.covariance,
                rgba(1.0, 0.5, 0.1, 0.5),
            );
        }
        // The range to the target seen; with several targets, none when its id is not in the
        // set (0: a version-1 recording).
        let seen = match self.config.targets.index_of(p.target_id) {
            Some(k) => self.config.targets.get(k),
            None if self.config.targets.len() == 1 => self.config.targets.get(0),
            None => None,
        };
        let range_m = seen.map(|t| (p.x_m - t.centre_m[0]).hypot(p.y_m - t.centre_m[1]));
        let v = json!({
            "valid": finite,
            "frame_seq": p.frame_seq,
            "target_id": p.target_id,
            "camera_id": p.camera_id,
            "x_m": num(p.x_m), "y_m": num(p.y_m), "yaw_deg": num(p.yaw_rad.to_degrees()),
            "sigma_x_mm": num(geometry::sd(&p.covariance, 0) * 1e3),
            "sigma_y_mm": num(geometry::sd(&p.covariance, 1) * 1e3),
            "sigma_yaw_deg": num(geometry::sd(&p.covariance, 2).to_degrees()),
            "reprojection_rms_px": num(p.reprojection_rms_px),
            "leds_used": p.leds_used,
            "range_m": range_m.map(num),
            "latency_ms": num(h.t_publish_ns as f64 / 1e6 - h.t_event_ns as f64 / 1e6),
        });
        log_json(&self.ch.vision_stats, &v, log_at);
    }

    /// A `platform/state` of `chain` (`back/platform/state` for the back one): the AGV →
    /// platform → camera transforms at its time ([`frame_ids`]). Counted only for a chain the
    /// config has not.
    pub fn platform(&mut self, chain: Chain, h: &MsgHeader, p: &PlatformState, log_ns: u64) {
        self.count(chain.topic(PlatformStateTopic::NAME), h.seq);
        let (Some(c), Some(ch)) = (
            self.config.chain(chain),
            self.ch.chains.get(chain_index(chain)),
        ) else {
            return;
        };
        let ts = self.t(h.t_event_ns);
        let log_at = self.at(log_ns);
        if p.angle_deg.is_finite() {
            let platform = geometry::platform_in_agv(
                c.rotation_centre_body_m,
                self.platform_z_m,
                p.angle_deg.to_radians(),
                c.calibration.yaw_offset_rad,
            );
            let camera = geometry::camera_in_platform(&c.calibration.rotation_centre_cam_m);
            let (platform_id, camera_id) = frame_ids(chain);
            if platform.is_finite() && camera.is_finite() {
                self.ch.tf.log_with_time(
                    &FrameTransforms {
                        transforms: vec![
                            transform(ts, "agv", platform_id, &platform),
                            transform(ts, platform_id, camera_id, &camera),
                        ],
                    },
                    log_at,
                );
            }
        }
        let v = json!({
            "angle_deg": num(p.angle_deg),
            "target_angle_deg": num(p.target_angle_deg),
            "moving": p.moving,
            "faults": p.faults,
        });
        log_json(&ch.platform_stats, &v, log_at);
    }

    /// A `health` report: a `Log` line when a node appears or its status or error changes.
    pub fn health(&mut self, h: &MsgHeader, p: &Health, log_ns: u64) {
        self.count(HealthTopic::NAME, h.seq);
        let node = p.node_name();
        self.last_health.insert(node.clone(), (log_ns, *p));
        let key = (p.status, p.last_error_code);
        if self.health.get(&node) == Some(&key) {
            return;
        }
        let first = !self.health.contains_key(&node);
        self.health.insert(node.clone(), key);
        let level = match p.status {
            HEALTH_OK => log::Level::Info,
            HEALTH_DEGRADED => log::Level::Warning,
            _ => log::Level::Error,
        };
        let status = status_name(p.status);
        let msg = format!(
            "{}{status}; last error code {}; {} errors, {} in, {} out",
            if first { "reporting: " } else { "" },
            p.last_error_code,
            p.errors,
            p.messages_in,
            p.messages_out
        );
        self.log(log_ns, level, &node, msg);
    }

    /// A `camera/frame` of `chain` that is counted, not shown (an older one of several
    /// waiting).
    pub fn count_frame(&mut self, chain: Chain, h: &FrameHeader) {
        self.count(chain.topic(CameraFrameTopic::NAME), h.msg.seq);
    }

    /// A `camera/frame` of `chain` (`back/camera/frame` for the back one): at most `image_hz`
    /// of each chain's become a small annotated JPEG, in the chain's camera frame.
    pub fn frame(&mut self, chain: Chain, h: &FrameHeader, pixels: &[u8], log_ns: u64) {
        self.count(chain.topic(CameraFrameTopic::NAME), h.msg.seq);
        if self.config.image_hz <= 0.0 {
            return;
        }
        let (Some(chain_config), Some(ch)) = (
            self.config.chain(chain),
            self.ch.chains.get(chain_index(chain)),
        ) else {
            return;
        };
        // Nobody to show it to (no client, no file): no detection, no JPEG.
        if !ch.image.has_sinks() && !ch.annotations.has_sinks() {
            return;
        }
        let t = h.msg.t_event_ns;
        let period = (1e9 / self.config.image_hz) as u64;
        let last_image = &mut self.last_image_ns[chain_index(chain)];
        if last_image.is_some_and(|last| t >= last && t < last.saturating_add(period)) {
            return;
        }
        *last_image = Some(t);
        let ts = self.t(t);
        let log_at = self.at(log_ns);
        let frame_id = frame_ids(chain).1;
        match annotate(
            h,
            pixels,
            &chain_config.camera,
            &self.config.targets,
            &self.config.image,
        ) {
            Ok(a) => {
                self.stats.images += 1;
                self.stats.image_bytes += a.jpeg.len() as u64;
                let c = &chain_config.camera;
                let f = a.factor as f64;
                // The small image's pinhole: the sensor's, shifted by the window and scaled.
                let fx = c.fx / f;
                let fy = c.fy / f;
                let cx = (c.cx - a.offset_px[0] as f64 + 0.5) / f - 0.5;
                let cy = (c.cy - a.offset_px[1] as f64 + 0.5) / f - 0.5;
                ch.calibration.log_with_time(
                    &CameraCalibration {
                        timestamp: Some(ts),
                        frame_id: frame_id.into(),
                        width: a.width,
                        height: a.height,
                        distortion_model: "plumb_bob".into(),
                        d: c.distortion.to_vec(),
                        k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                        p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
                    },
                    log_at,
                );
                ch.image.log_with_time(
                    &CompressedImage {
                        timestamp: Some(ts),
                        frame_id: frame_id.into(),
                        data: a.jpeg.into(),
                        format: "jpeg".into(),
                    },
                    log_at,
                );
                let mut ann = a.annotations;
                for c in &mut ann.circles {
                    c.timestamp = Some(ts);
                }
                for p in &mut ann.points {
                    p.timestamp = Some(ts);
                }
                for x in &mut ann.texts {
                    x.timestamp = Some(ts);
                }
                ann.timestamp = Some(ts);
                ch.annotations.log_with_time(&ann, log_at);
            }
            Err(e) => {
                self.stats.bad_frames += 1;
                // Once per bad stretch, not once per frame.
                if self.stats.bad_frames == 1 || log_ns >= self.last_log_ns.saturating_add(10 * SEC)
                {
                    self.last_log_ns = log_ns;
                    self.log(
                        log_ns,
                        log::Level::Warning,
                        "view",
                        format!("frame {} not shown: {e}", h.msg.seq),
                    );
                }
            }
        }
    }

    /// The ground truth of a simulation at `t_ns` (its event time): `x, y, yaw` (m, rad).
    pub fn truth(&mut self, t_ns: u64, pose: [f64; 3], log_ns: u64) {
        // Not finite, or not after the last sample (the truth is a time series): not used.
        if !pose.iter().all(|v| v.is_finite()) || self.truth.back().is_some_and(|(t, _)| *t >= t_ns)
        {
            *self
                .stats
                .undecodable
                .entry("sim/truth".into())
                .or_default() += 1;
            return;
        }
        let ctx = self.ctx.clone();
        let ch = self
            .ch
            .truth_pose
            .get_or_insert_with(|| ctx.channel_builder(topics::TRUTH_POSE).build());
        let f = Frame::planar(pose[0], pose[1], 0.0, pose[2]);
        let ts = stamp(t_ns.saturating_add(self.offset_ns));
        ch.log_with_time(&in_world(ts, &f), log_ns.saturating_add(self.offset_ns));
        self.truth.push_back((t_ns, pose));
        while self
            .truth
            .front()
            .is_some_and(|(t, _)| t.saturating_add(10 * SEC) < t_ns)
        {
            self.truth.pop_front();
        }
        if self
            .truth_trail
            .back()
            .is_none_or(|(t, _)| t_ns >= t.saturating_add(TRAIL_STEP_NS))
        {
            self.truth_trail.push_back((t_ns, pose));
        }
        self.flush_stats(t_ns, log_ns);
        let horizon = (self.config.trail_s * 1e9) as u64;
        while self
            .truth_trail
            .front()
            .is_some_and(|(t, _)| t.saturating_add(horizon) < t_ns)
        {
            self.truth_trail.pop_front();
        }
    }

    /// The truth at `t_ns`, interpolated between its samples (`None` outside them).
    fn truth_at(&self, t_ns: u64) -> Option<[f64; 3]> {
        let i = self.truth.partition_point(|(t, _)| *t < t_ns);
        let (t1, p1) = self.truth.get(i)?;
        if *t1 == t_ns {
            return Some(*p1);
        }
        let (t0, p0) = self.truth.get(i.checked_sub(1)?)?;
        let span = t1.saturating_sub(*t0);
        let a = if span == 0 {
            0.0
        } else {
            t_ns.saturating_sub(*t0) as f64 / span as f64
        };
        let dyaw = agvloc_fusion::sr_cdkf::wrap(p1[2] - p0[2]);
        Some([
            p0[0] + a * (p1[0] - p0[0]),
            p0[1] + a * (p1[1] - p0[1]),
            agvloc_fusion::sr_cdkf::wrap(p0[2] + a * dyaw),
        ])
    }

    /// Once a second of `now_ns`: the static scene (for clients that join late), the
    /// trajectories and the rates. The caller paces it: live by the host clock, an export by
    /// the recording's log time (call it after each message).
    pub fn tick(&mut self, now_ns: u64) {
        if self
            .last_tick_ns
            .is_some_and(|t| now_ns < t.saturating_add(SEC) && now_ns >= t)
        {
            return;
        }
        let dt_s = self
            .last_tick_ns
            .map_or(1.0, |t| (now_ns.saturating_sub(t) as f64 / 1e9).max(1e-3));
        self.last_tick_ns = Some(now_ns);
        let ts = self.t(now_ns);
        let log_at = self.at(now_ns);
        self.ch.scene.log_with_time(
            &SceneUpdate {
                entities: self.static_entities(ts),
                ..Default::default()
            },
            log_at,
        );
        let poses = |trail: &VecDeque<(u64, [f64; 3])>| PosesInFrame {
            timestamp: Some(ts),
            frame_id: "world".into(),
            poses: trail
                .iter()
                .filter_map(|(_, p)| pose_of(&Frame::planar(p[0], p[1], 0.0, p[2])))
                .collect(),
        };
        self.ch
            .trajectory
            .log_with_time(&poses(&self.trail), log_at);
        if !self.truth_trail.is_empty() {
            let ctx = self.ctx.clone();
            let msg = poses(&self.truth_trail);
            self.ch
                .truth_trajectory
                .get_or_insert_with(|| ctx.channel_builder(topics::TRUTH_TRAJECTORY).build())
                .log_with_time(&msg, log_at);
        }
        let mut v = Map::new();
        for (t, c) in &mut self.counts {
            let key = rate_key(t);
            v.insert(format!("{key}_hz"), num(c.in_window as f64 / dt_s));
            v.insert(format!("{key}_lost"), json!(c.lost));
            c.in_window = 0;
        }
        v.insert("images".into(), json!(self.stats.images));
        v.insert("image_bytes".into(), json!(self.stats.image_bytes));
        v.insert("bad_frames".into(), json!(self.stats.bad_frames));
        let v = Value::Object(v);
        log_json(&self.ch.rates, &v, log_at);
        if !self.last_health.is_empty() {
            let mut nodes = Map::new();
            for (name, (at, h)) in &self.last_health {
                nodes.insert(
                    name.clone(),
                    json!({
                        "status": status_name(h.status),
                        "status_code": h.status,
                        "last_error_code": h.last_error_code,
                        "errors": h.errors,
                        "messages_in": h.messages_in,
                        "messages_out": h.messages_out,
                        "age_s": num(now_ns.saturating_sub(*at) as f64 / 1e9),
                    }),
                );
            }
            let v = json!({ "nodes": nodes });
            log_json(&self.ch.health, &v, log_at);
        }
    }

    /// The AGV's outline, the rotation centre, the camera's field of view and the target.
    fn static_entities(&self, ts: Timestamp) -> Vec<SceneEntity> {
        let [l, w] = self.config.agv_size_m;
        let outline: Vec<Point3> = [
            [l / 2.0, w / 2.0],
            [l / 2.0, -w / 2.0],
            [-l / 2.0, -w / 2.0],
            [-l / 2.0, w / 2.0],
        ]
        .iter()
        .map(|p| Point3 {
            x: p[0],
            y: p[1],
            z: 0.0,
        })
        .collect();
        let agv = SceneEntity {
            timestamp: Some(ts),
            frame_id: "agv".into(),
            id: "agv".into(),
            frame_locked: true,
            cubes: vec![CubePrimitive {
                pose: pose_of(&Frame::planar(0.0, 0.0, 0.2, 0.0)),
                size: Some(Vector3 { x: l, y: w, z: 0.4 }),
                color: rgba(0.3, 0.5, 0.9, 0.25),
            }],
            lines: vec![
                LinePrimitive {
                    r#type: line_primitive::Type::LineLoop as i32,
                    pose: pose_of(&Frame::planar(0.0, 0.0, 0.0, 0.0)),
                    thickness: 0.03,
                    points: outline,
                    color: rgba(0.3, 0.5, 1.0, 1.0),
                    ..Default::default()
                },
                // Forward.
                LinePrimitive {
                    r#type: line_primitive::Type::LineStrip as i32,
                    pose: pose_of(&Frame::planar(0.0, 0.0, 0.0, 0.0)),
                    thickness: 0.03,
                    points: vec![
                        Point3 {
                            x: l / 2.0 - 0.6,
                            y: 0.4,
                            z: 0.0,
                        },
                        Point3 {
                            x: l / 2.0 - 0.1,
                            y: 0.0,
                            z: 0.0,
                        },
                        Point3 {
                            x: l / 2.0 - 0.6,
                            y: -0.4,
                            z: 0.0,
                        },
                    ],
                    color: rgba(0.3, 0.5, 1.0, 1.0),
                    ..Default::default()
                },
            ],
            ..Default::default()
        };
        let mut entities = vec![agv];
        // Each chain's rotation centre and field of view, in its own frames.
        for (chain, c) in self.config.chains() {
            let (platform_id, camera_id) = frame_ids(chain);
            entities.push(SceneEntity {
                timestamp: Some(ts),
                frame_id: platform_id.into(),
                id: platform_id.into(),
                frame_locked: true,
                spheres: vec![SpherePrimitive {
                    pose: pose_of(&Frame::planar(0.0, 0.0, 0.0, 0.0)),
                    size: Some(Vector3 {
                        x: 0.15,
                        y: 0.15,
                        z: 0.15,
                    }),
                    color: rgba(0.9, 0.9, 0.9, 0.8),
                }],
                ..Default::default()
            });
            entities.push(SceneEntity {
                timestamp: Some(ts),
                frame_id: camera_id.into(),
                id: match chain {
                    Chain::Front => "field_of_view".into(),
                    Chain::Back => "back_field_of_view".into(),
                },
                frame_locked: true,
                metadata: vec![foxglove::messages::KeyValuePair {
                    key: "drawn".into(),
                    value: "image corners, 3.5 m and 10 m (the working band)".into(),
                }],
                lines: vec![LinePrimitive {
                    r#type: line_primitive::Type::LineList as i32,
                    pose: pose_of(&Frame::planar(0.0, 0.0, 0.0, 0.0)),
                    thickness: 0.015,
                    points: geometry::frustum(&c.camera, 3.5, 10.0)
                        .iter()
                        .map(point)
                        .collect(),
                    color: rgba(1.0, 0.9, 0.2, 0.8),
                    ..Default::default()
                }],
                ..Default::default()
            });
        }
        let several = self.config.targets.len() > 1;
        for (id, t) in self.config.targets.iter() {
            let (centre, yaw, size) = geometry::board(t);
            let mut board = Frame::planar(centre[0], centre[1], centre[2], yaw);
            board.translation = centre;
            let target = SceneEntity {
                timestamp: Some(ts),
                frame_id: "world".into(),
                id: if several {
                    format!("target/{id}")
                } else {
                    "target".into()
                },
                metadata: vec![
                    foxglove::messages::KeyValuePair {
                        key: "name".into(),
                        value: t.name.clone(),
                    },
                    foxglove::messages::KeyValuePair {
                        key: "target_id".into(),
                        value: id.to_string(),
                    },
                ],
                cubes: vec![CubePrimitive {
                    pose: pose_of(&board),
                    size: vec3(&size),
                    color: rgba(0.15, 0.15, 0.15, 0.8),
                }],
                spheres: t
                    .leds
                    .iter()
                    .map(|l| SpherePrimitive {
                        pose: pose_of(&Frame {
                            translation: l.position_m,
                            rotation: UnitQuaternion::identity(),
                        }),
                        size: Some(Vector3 {
                            x: 0.03,
                            y: 0.03,
                            z: 0.03,
                        }),
                        color: rgba(1.0, 0.2, 0.2, 1.0),
                    })
                    .collect(),
                texts: t
                    .leds
                    .iter()
                    .map(|l| TextPrimitive {
                        pose: pose_of(&Frame {
                            translation: l.position_m + nalgebra::Vector3::new(0.0, 0.0, 0.03),
                            rotation: UnitQuaternion::identity(),
                        }),
                        billboard: true,
                        font_size: 12.0,
                        scale_invariant: true,
                        color: rgba(1.0, 1.0, 1.0, 1.0),
                        text: l.id.to_string(),
                    })
                    .collect(),
                ..Default::default()
            };
            entities.push(target);
        }
        entities
    }
}

/// Where a chain's channels and state are kept: the front one first.
fn chain_index(chain: Chain) -> usize {
    chain.camera_id() as usize
}

/// The back camera's `vision/pose` in `/rates` (`back_vision_pose_hz`, `…_lost`): its vision
/// node's own sequence, counted apart from the front one's.
const BACK_VISION_POSE: &str = "back/vision/pose";

/// A bus topic as a field name: `fusion/pose` → `fusion_pose` (Foxglove's message paths do
/// not take a `/` in a field).
fn rate_key(topic: &str) -> String {
    topic.replace('/', "_")
}

/// `/rates`: per bus topic `<topic>_hz` (messages per second over the last second) and
/// `<topic>_lost` (sequence gaps since the view started), and the images sent.
fn rates_schema() -> Value {
    let mut m = Map::new();
    // The back camera chain's topics, and its camera's `vision/pose` (counted apart).
    let back = agvloc_bus::topic::BACK_TOPICS
        .iter()
        .copied()
        .filter(|t| !agvloc_bus::topic::base_topic(t).starts_with("raw/"));
    let topics = agvloc_bus::topic::FIXED_TOPICS
        .iter()
        .copied()
        .chain([CameraFrameTopic::NAME, LogTopic::NAME])
        .chain(back)
        .chain([BACK_VISION_POSE]);
    for t in topics {
        let key = rate_key(t);
        m.insert(
            format!("{key}_hz"),
            json!({"type": ["number", "null"], "description": format!("{t}: messages per second over the last second")}),
        );
        m.insert(
            format!("{key}_lost"),
            json!({"type": "integer", "description": format!("{t}: messages the view missed (sequence gaps) since it started")}),
        );
    }
    for k in ["images", "image_bytes", "bad_frames"] {
        m.insert(k.into(), json!({"type": "integer"}));
    }
    Value::Object(m)
}

fn status_name(status: u32) -> &'static str {
    match status {
        HEALTH_OK => "ok",
        HEALTH_DEGRADED => "degraded",
        HEALTH_FAULT => "fault",
        _ => "unknown status",
    }
}

fn transform(ts: Timestamp, parent: &str, child: &str, f: &Frame) -> FrameTransform {
    FrameTransform {
        timestamp: Some(ts),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: vec3(&f.translation),
        rotation: quat(&f.rotation),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A context with an in-memory MCAP sink, so that every message is really encoded.
    fn recorded() -> (
        Arc<Context>,
        foxglove::McapWriterHandle<std::io::Cursor<Vec<u8>>>,
    ) {
        let ctx = Context::new();
        let sink = ctx
            .mcap_writer()
            .create(std::io::Cursor::new(Vec::new()))
            .unwrap();
        (ctx, sink)
    }

    /// Every message the sink got, decoded with the SDK's own types: its debug form holds no
    /// NaN or infinity (protobuf), or it is JSON (serde_json holds neither).
    fn assert_all_finite(sink: foxglove::McapWriterHandle<std::io::Cursor<Vec<u8>>>) -> usize {
        use foxglove::messages as m;
        use foxglove::Decode;
        fn debug<T: Decode + std::fmt::Debug>(data: &[u8]) -> String {
            format!(
                "{:?}",
                T::decode(data).expect("decodes with its own schema")
            )
        }
        let bytes = sink.close().unwrap().into_inner();
        let reader = agvloc_record::Reader::from_bytes(bytes, "proptest").unwrap();
        let mut n = 0;
        for rec in reader {
            let rec = rec.unwrap();
            let name = rec
                .channel
                .schema
                .as_ref()
                .map_or("", |s| s.name.as_str())
                .to_owned();
            let text = match name.as_str() {
                "foxglove.PoseInFrame" => debug::<m::PoseInFrame>(&rec.data),
                "foxglove.PosesInFrame" => debug::<m::PosesInFrame>(&rec.data),
                "foxglove.FrameTransforms" => debug::<m::FrameTransforms>(&rec.data),
                "foxglove.SceneUpdate" => debug::<m::SceneUpdate>(&rec.data),
                "foxglove.Log" => debug::<m::Log>(&rec.data),
                "foxglove.CameraCalibration" => debug::<m::CameraCalibration>(&rec.data),
                "foxglove.ImageAnnotations" => debug::<m::ImageAnnotations>(&rec.data),
                "foxglove.CompressedImage" => debug::<m::CompressedImage>(&rec.data)
                    .chars()
                    .take(200)
                    .collect(),
                _ => {
                    serde_json::from_slice::<Value>(&rec.data).expect("JSON");
                    String::new()
                }
            };
            for bad in [": NaN", ": inf", ": -inf"] {
                assert!(!text.contains(bad), "{name}: {text}");
            }
            n += 1;
        }
        n
    }

    /// The default scene with a back camera chain: the front one's camera and calibration,
    /// its rotation centre 2.83 m behind the control centre, turned about.
    fn two_camera_config() -> SceneConfig {
        let front = SceneConfig::default();
        SceneConfig {
            back: Some(ChainView {
                camera: front.camera,
                calibration: front.calibration,
                rotation_centre_body_m: [-2.83, 0.01],
            }),
            ..front
        }
    }

    /// Recorded bytes of `topic` from arbitrary bytes: exactly the topic's length (so that they
    /// decode, with whatever numbers they hold) or any length.
    fn bytes_for(topic: &str, raw: &[u8], exact: bool) -> Vec<u8> {
        use agvloc_bus::wire::WireField;
        let len = match topic {
            "fusion/pose" | "sim/agvloc" => MsgHeader::WIRE_LEN + FusionPose::WIRE_LEN,
            "vision/pose" => MsgHeader::WIRE_LEN + VisionPose::WIRE_LEN,
            "platform/state" | "back/platform/state" => {
                MsgHeader::WIRE_LEN + PlatformState::WIRE_LEN
            }
            "health" => MsgHeader::WIRE_LEN + Health::WIRE_LEN,
            _ => raw.len(),
        };
        if exact {
            raw.iter().copied().cycle().take(len).collect()
        } else {
            raw.to_vec()
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        /// Whatever bytes a recording holds under any topic, the view converts them or counts
        /// them as undecodable: no panic, and every message it sends is finite.
        #[test]
        fn any_bytes_under_any_topic_are_shown_finite_or_counted(
            topic in prop::sample::select(vec![
                "fusion/pose", "sim/agvloc", "vision/pose", "platform/state", "health",
                "camera/frame", "sim/truth", "imu/sample", "raw/imu", "log", "nonsense",
                "back/platform/state", "back/camera/frame", "back/vision/blobs",
            ]),
            raw in prop::collection::vec(any::<u8>(), 1..400),
            exact in any::<bool>(),
            log_ns in prop::collection::vec(any::<u64>(), 3),
            two_cameras in any::<bool>(),
        ) {
            let (ctx, sink) = recorded();
            let config = if two_cameras { two_camera_config() } else { SceneConfig::default() };
            let mut scene = Scene::new(&ctx, config, 0).unwrap();
            let bytes = bytes_for(topic, &raw, exact);
            for t in &log_ns {
                scene.wire(topic, &bytes, *t);
                scene.tick(*t);
            }
            scene.finish(log_ns[0]);
            drop(scene);
            assert_all_finite(sink);
        }

        /// Poses with any numbers (NaN, ∞, huge covariances) and any times, and a truth: what
        /// is sent is finite.
        #[test]
        fn any_pose_numbers_and_times_are_sent_finite_or_not_at_all(
            xs in prop::collection::vec(prop_oneof![any::<f64>(), Just(f64::NAN), Just(f64::INFINITY), -1e3..1e3f64], 15),
            t in any::<u64>(),
            seq in any::<u64>(),
            state in 0u32..6,
        ) {
            let (ctx, sink) = recorded();
            let mut scene = Scene::new(&ctx, two_camera_config(), 0).unwrap();
            let h = MsgHeader { seq, t_event_ns: t, t_publish_ns: t.wrapping_sub(1) };
            let mut cov = [0.0; 9];
            cov.copy_from_slice(&xs[3..12]);
            let f = FusionPose { x_m: xs[0], y_m: xs[1], yaw_rad: xs[2], covariance: cov,
                vx_mps: xs[12], vy_mps: xs[13], omega_radps: xs[14], state, ..Default::default() };
            scene.truth(t, [xs[0], xs[1], xs[2]], t);
            scene.fusion(&h, &f, t);
            let v = VisionPose { x_m: xs[0], y_m: xs[1], yaw_rad: xs[2], covariance: cov, ..Default::default() };
            scene.vision(&h, &v, t);
            for chain in Chain::ALL {
                scene.platform(chain, &h, &PlatformState { angle_deg: xs[4], ..Default::default() }, t);
            }
            scene.truth(t.saturating_add(1), [xs[1], xs[0], xs[2]], t);
            scene.fusion(&h, &f, t.saturating_add(1));
            scene.tick(t);
            scene.finish(t);
            drop(scene);
            prop_assert!(assert_all_finite(sink) > 0);
        }
    }

    /// A back camera chain is drawn in frames of its own (`back_platform`, `back_camera`) at
    /// its own rotation centre and calibration, its platform and image on channels of their
    /// own; without one in the config its topics are only counted.
    #[test]
    fn a_back_chain_is_drawn_in_frames_of_its_own() {
        use agvloc_bus::wire::Wire;
        use foxglove::messages as m;
        use foxglove::Decode;
        let msg = |header: MsgHeader, payload: &dyn Fn() -> Vec<u8>| {
            let mut b = header.to_wire();
            b.extend(payload());
            b
        };
        let h = |seq: u64, t: u64| MsgHeader {
            seq,
            t_event_ns: t,
            t_publish_ns: t + 1_000,
        };
        let state = |angle_deg: f64| {
            move || {
                PlatformState {
                    angle_deg,
                    ..Default::default()
                }
                .to_wire()
            }
        };
        // A 64 × 48 dark frame (no LEDs), as a camera node publishes it.
        let frame = |seq: u64, t: u64| {
            let fh = FrameHeader {
                msg: h(seq, t),
                width: 64,
                height: 48,
                pixel_format: PIXEL_FORMAT_MONO8,
                ..Default::default()
            };
            let mut b = fh.to_wire();
            b.extend(vec![3u8; 64 * 48]);
            b
        };
        let mut config = two_camera_config();
        let back_offset = 0.1;
        config.back.as_mut().unwrap().calibration.yaw_offset_rad = back_offset;
        let front_offset = config.calibration.yaw_offset_rad;
        for two in [true, false] {
            let (ctx, sink) = recorded();
            let c = if two {
                config.clone()
            } else {
                SceneConfig::default()
            };
            let mut scene = Scene::new(&ctx, c, 0).unwrap();
            scene.wire("platform/state", &msg(h(1, 1_000), &state(10.0)), 2_000);
            scene.wire(
                "back/platform/state",
                &msg(h(1, 1_000), &state(190.0)),
                2_000,
            );
            scene.wire("camera/frame", &frame(1, 3_000), 4_000);
            scene.wire("back/camera/frame", &frame(1, 3_000), 4_000);
            scene.tick(5_000);
            let stats = scene.stats();
            assert_eq!(stats.messages_in.get("back/platform/state"), Some(&1));
            assert_eq!(stats.messages_in.get("back/camera/frame"), Some(&1));
            assert_eq!(stats.images, if two { 2 } else { 1 });
            drop(scene);
            let bytes = sink.close().unwrap().into_inner();
            let mut tf = BTreeMap::new();
            let mut images = BTreeMap::new();
            let mut platform_angles = BTreeMap::new();
            let mut scene_ids = Vec::new();
            for r in agvloc_record::Reader::from_bytes(bytes, "view").unwrap() {
                let r = r.unwrap();
                match r.channel.topic.as_str() {
                    topics::TF => {
                        for t in m::FrameTransforms::decode(&r.data[..]).unwrap().transforms {
                            let q = t.rotation.unwrap();
                            let yaw = 2.0 * q.z.atan2(q.w);
                            let p = t.translation.unwrap();
                            tf.insert((t.parent_frame_id, t.child_frame_id), (p.x, p.y, yaw));
                        }
                    }
                    topics::IMAGE | topics::BACK_IMAGE => {
                        let i = m::CompressedImage::decode(&r.data[..]).unwrap();
                        images.insert(r.channel.topic.clone(), i.frame_id);
                    }
                    topics::PLATFORM_STATS | topics::BACK_PLATFORM_STATS => {
                        let v: Value = serde_json::from_slice(&r.data).unwrap();
                        platform_angles.insert(r.channel.topic.clone(), v["angle_deg"].clone());
                    }
                    topics::SCENE => {
                        for e in m::SceneUpdate::decode(&r.data[..]).unwrap().entities {
                            scene_ids.push((e.id, e.frame_id));
                        }
                    }
                    _ => {}
                }
            }
            let wrap = agvloc_fusion::sr_cdkf::wrap;
            let front = tf[&("agv".to_owned(), "platform".to_owned())];
            assert!(
                (front.0 - 2.83).abs() < 1e-12 && front.1.abs() < 1e-12,
                "{front:?}"
            );
            assert!(wrap(front.2 - 10f64.to_radians() - front_offset).abs() < 1e-9);
            assert!(tf.contains_key(&("platform".to_owned(), "camera".to_owned())));
            assert_eq!(
                images.get(topics::IMAGE).map(String::as_str),
                Some("camera")
            );
            assert_eq!(platform_angles[topics::PLATFORM_STATS], json!(10.0));
            let has = |id: &str, frame: &str| {
                scene_ids
                    .iter()
                    .any(|(i, f)| i.as_str() == id && f.as_str() == frame)
            };
            assert!(has("platform", "platform") && has("field_of_view", "camera"));
            let back_key = ("agv".to_owned(), "back_platform".to_owned());
            if two {
                let back = tf[&back_key];
                assert!((back.0 + 2.83).abs() < 1e-12 && (back.1 - 0.01).abs() < 1e-12);
                assert!(wrap(back.2 - 190f64.to_radians() - back_offset).abs() < 1e-9);
                assert!(tf.contains_key(&("back_platform".to_owned(), "back_camera".to_owned())));
                assert_eq!(
                    images.get(topics::BACK_IMAGE).map(String::as_str),
                    Some("back_camera")
                );
                assert_eq!(platform_angles[topics::BACK_PLATFORM_STATS], json!(190.0));
                assert!(has("back_platform", "back_platform"));
                assert!(has("back_field_of_view", "back_camera"));
            } else {
                assert!(!tf.contains_key(&back_key), "{tf:?}");
                assert!(!images.contains_key(topics::BACK_IMAGE));
                assert!(!platform_angles.contains_key(topics::BACK_PLATFORM_STATS));
                assert!(!scene_ids.iter().any(|(i, _)| i.starts_with("back_")));
            }
        }
    }

    /// A node's line on `log` is a `Log` of that node, at the time it was logged, with its
    /// level and text; lines its process lost are said before it; bad lines are counted.
    #[test]
    fn log_lines_become_logs_of_their_node() {
        use agvloc_bus::wire::Wire;
        use foxglove::Decode;
        let (ctx, sink) = recorded();
        let mut scene = Scene::new(&ctx, SceneConfig::default(), 1_000).unwrap();
        let line = |level: u32, dropped: u32, text: &str| {
            let h = LogHeader {
                msg: MsgHeader {
                    seq: 3,
                    t_event_ns: 5_000,
                    t_publish_ns: 6_000,
                },
                level,
                dropped_before: dropped,
                node: name_field("plc"),
            };
            let mut b = h.to_wire();
            b.extend(text.as_bytes());
            b
        };
        scene.wire("log", &line(LOG_ERROR, 0, "agvloc_plc: PLC silent"), 7_000);
        scene.wire(
            "log",
            &line(LOG_INFO, 2, "agvloc_plc: PLC connected"),
            8_000,
        );
        scene.wire("log", &[1, 2, 3], 9_000);
        assert_eq!(scene.stats.undecodable.get("log"), Some(&1));
        drop(scene);
        let bytes = sink.close().unwrap().into_inner();
        let logs: Vec<(u64, m::Log)> = agvloc_record::Reader::from_bytes(bytes, "log")
            .unwrap()
            .map(|r| r.unwrap())
            .filter(|r| r.channel.topic == topics::LOG)
            .map(|r| (r.log_time_ns, m::Log::decode(&r.data[..]).unwrap()))
            .collect();
        use foxglove::messages as m;
        let said: Vec<_> = logs
            .iter()
            .map(|(t, l)| (*t, l.level, l.name.as_str(), l.message.as_str()))
            .collect();
        assert_eq!(
            said,
            [
                (8_000, 4, "plc", "agvloc_plc: PLC silent"),
                (
                    9_000,
                    3,
                    "log",
                    "2 log lines were lost before this line of plc (a full queue or a failed publish)"
                ),
                (9_000, 2, "plc", "agvloc_plc: PLC connected"),
            ]
        );
        let ts = logs[0].1.timestamp.unwrap();
        assert_eq!(
            (ts.sec(), ts.nsec()),
            (0, 6_000),
            "its own time, on the view's offset"
        );
    }

    /// docs/foxglove/agvloc-layout.json (one camera) and agvloc-layout-two-cameras.json name
    /// only channels the view sends, and only fields their schemas declare.
    #[test]
    fn the_layouts_name_only_channels_and_fields_the_view_sends() {
        for (layout, config) in [
            (
                include_str!("../../docs/foxglove/agvloc-layout.json"),
                SceneConfig::default(),
            ),
            (
                include_str!("../../docs/foxglove/agvloc-layout-two-cameras.json"),
                two_camera_config(),
            ),
        ] {
            let two = config.back.is_some();
            layout_names_what_is_sent(&serde_json::from_str(layout).unwrap(), config, two);
        }
    }

    fn layout_names_what_is_sent(layout: &Value, config: SceneConfig, two: bool) {
        let ctx = Context::new();
        let scene = Scene::new(&ctx, config, 0).unwrap();
        let json: BTreeMap<String, Value> = scene.json_schemas().into_iter().collect();
        let back = [
            topics::BACK_IMAGE,
            topics::BACK_ANNOTATIONS,
            topics::BACK_CALIBRATION,
            topics::BACK_PLATFORM_STATS,
        ];
        let mut all = vec![
            topics::FUSION_POSE,
            topics::VISION_POSE,
            topics::TRUTH_POSE,
            topics::TRAJECTORY,
            topics::TRUTH_TRAJECTORY,
            topics::TF,
            topics::SCENE,
            topics::COVARIANCE,
            topics::IMAGE,
            topics::ANNOTATIONS,
            topics::CALIBRATION,
            topics::LOG,
            topics::FUSION_STATS,
            topics::VISION_STATS,
            topics::PLATFORM_STATS,
            topics::RATES,
            topics::HEALTH,
        ];
        if two {
            all.extend(back);
        }
        // Every string that starts with a '/' is a topic, perhaps with a field path.
        fn strings(v: &Value, out: &mut Vec<String>) {
            match v {
                Value::String(s) if s.starts_with('/') => out.push(s.clone()),
                Value::Array(a) => a.iter().for_each(|x| strings(x, out)),
                Value::Object(m) => m.iter().for_each(|(k, x)| {
                    if k.starts_with('/') {
                        out.push(k.clone());
                    }
                    strings(x, out)
                }),
                _ => {}
            }
        }
        let mut refs = Vec::new();
        strings(&layout["configById"], &mut refs);
        assert!(refs.len() > 20, "{refs:?}");
        for r in &refs {
            let (topic, field) = match r.split_once('.') {
                Some((t, f)) => (t, Some(f)),
                None => (r.as_str(), None),
            };
            assert!(all.contains(&topic), "{r}: no such channel");
            if let Some(f) = field {
                let schema = json
                    .get(topic)
                    .unwrap_or_else(|| panic!("{r}: not a JSON channel"));
                let first = f.split(['.', '[']).next().unwrap();
                assert!(
                    schema["properties"].get(first).is_some(),
                    "{r}: no field {first}"
                );
            }
        }
        // Every panel the tree places is configured, and every configured panel is placed.
        fn leaves(v: &Value, out: &mut Vec<String>) {
            match v {
                Value::String(s) => out.push(s.clone()),
                Value::Object(m) => {
                    leaves(&m["first"], out);
                    leaves(&m["second"], out);
                }
                _ => {}
            }
        }
        let mut placed = Vec::new();
        leaves(&layout["layout"], &mut placed);
        let mut configured: Vec<String> = layout["configById"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect();
        placed.sort();
        configured.sort();
        assert_eq!(placed, configured);
    }
}

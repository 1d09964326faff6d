//! `agvloc.toml`: the whole system on one AGV — its devices, camera, target, calibration,
//! fusion, gateway, the bus domain and the restart policy (docs/deployment.md). A section
//! present is a node started; every value, and every file a section names, is checked before
//! anything starts, and an error names the file and the line.

use crate::nodes::blackbox::BlackBoxSettings;
use crate::nodes::serial::SerialSource;
use crate::supervisor::{Factory, RestartPolicy};
use agvloc_bus::topic::Chain;
use agvloc_camera::exposure::ExposureConfig;
use agvloc_camera::node::{Latch, NodeConfig as CameraConfig};
use agvloc_camera::{DeviceSpec, FileOptions, Roi, Settings, Trigger};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::kinematics::Geometry;
use agvloc_fusion::node::{NodeConfig as FusionConfig, NodeSettings, VisionCorrelation};
use agvloc_fusion::target::{Target, TargetSet};
use agvloc_fusion::vision::{Calibration, VisionConfig};
use agvloc_gateway::GatewayConfig;
use agvloc_plc::receiver::{AllowedSources, Listen};
use agvloc_protocols::plc_telegram::Limits;
use serde::Deserialize;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// An error of the configuration: the file, the line when known, what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{path}:{line}: {message}")]
pub struct ConfigError {
    /// The file.
    pub path: String,
    /// 1-based line (1 when the whole file is meant).
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

/// The file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunFile {
    /// The bus domain (default `agvloc`, the production domain).
    pub domain: Option<String>,
    /// The restart policy of every node.
    #[serde(default)]
    pub supervision: RestartPolicy,
    /// The rotating platform.
    pub platform: Option<PlatformSection>,
    /// The IMU.
    pub imu: Option<ImuSection>,
    /// The PLC's odometry telegrams.
    pub plc: Option<PlcSection>,
    /// The camera.
    pub camera: Option<CameraSection>,
    /// The vision.
    pub vision: Option<VisionSection>,
    /// The fusion.
    pub fusion: Option<FusionSection>,
    /// The gateway to the PLC (the keys of docs/gateway.md's gateway.toml).
    pub gateway: Option<GatewayConfig>,
    /// The black box: every topic into a ring of recordings.
    pub blackbox: Option<BlackBoxSettings>,
    /// A second camera chain at the AGV's back (`[back.platform]`, `[back.camera]`,
    /// `[back.vision]`): camera 1, fused through `[fusion.back]` (docs/targets.md, "Two
    /// cameras").
    pub back: Option<BackSections>,
}

/// `[back.*]`: the back camera chain's sections, with the keys of the front chain's.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackSections {
    /// `[back.platform]`: its rotating platform.
    pub platform: Option<PlatformSection>,
    /// `[back.camera]`: its camera.
    pub camera: Option<CameraSection>,
    /// `[back.vision]`: the vision of its frames (its own intrinsics and calibration; the
    /// targets are the hall's, as the front's).
    pub vision: Option<VisionSection>,
}

fn yes() -> bool {
    true
}

/// `[platform]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlatformSection {
    /// Serial port (a udev symlink such as /dev/agvloc-platform).
    pub port: PathBuf,
    /// Baud rate.
    #[serde(default = "PlatformSection::baud")]
    pub baud: u32,
    /// Pelco-D address.
    #[serde(default = "PlatformSection::address")]
    pub address: u8,
    /// Soft limits, degrees.
    #[serde(default = "PlatformSection::limits")]
    pub limits_deg: [f64; 2],
    /// Whether the head acknowledges commands: `auto`, `always`, `never`.
    #[serde(default = "PlatformSection::ack")]
    pub ack: String,
    /// Reply timeout, ms.
    #[serde(default = "PlatformSection::reply_timeout")]
    pub reply_timeout_ms: u64,
    /// Keep the target centred (servo tracking).
    #[serde(default = "yes")]
    pub track: bool,
    /// The head's pan speed at Pelco-D speed 0x3F, deg/s (its datasheet): the servo turns the
    /// head at a speed to follow the target.
    #[serde(default = "PlatformSection::pan_speed")]
    pub pan_speed_dps: f64,
    /// Hand over between the targets of `[vision] target` (a targets.toml whose targets all
    /// have `facing_deg`): choose the target from the fused pose and point at it
    /// (docs/targets.md, "Hand-over"). Needs `[vision]` and `[fusion]`.
    #[serde(default)]
    pub handover: bool,
}

impl PlatformSection {
    fn baud() -> u32 {
        9600
    }
    fn address() -> u8 {
        1
    }
    fn limits() -> [f64; 2] {
        [0.0, 359.99]
    }
    fn ack() -> String {
        "auto".into()
    }
    fn reply_timeout() -> u64 {
        100
    }
    fn pan_speed() -> f64 {
        30.0
    }
}

/// `[imu]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuSection {
    /// Serial port.
    pub port: PathBuf,
    /// Baud rate.
    #[serde(default = "ImuSection::baud")]
    pub baud: u32,
    /// Output rate to configure, Hz.
    #[serde(default = "ImuSection::rate")]
    pub rate_hz: u16,
    /// Do not configure: listen to a device already measuring.
    #[serde(default)]
    pub passive: bool,
}

impl ImuSection {
    fn baud() -> u32 {
        115_200
    }
    fn rate() -> u16 {
        60
    }
}

/// `[plc]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlcSection {
    /// udp://HOST:PORT or tcp://HOST:PORT.
    pub listen: String,
    /// The PLC's address(es): telegrams from any other are refused.
    #[serde(default)]
    pub allow_source: Vec<IpAddr>,
    /// Wheel positions (agv.toml); needed for `odometry/twist`.
    pub geometry: Option<PathBuf>,
    /// Largest believable |steering angle|, degrees.
    #[serde(default = "PlcSection::steer")]
    pub max_steer_deg: f32,
    /// Largest believable |wheel speed|, m/s.
    #[serde(default = "PlcSection::speed")]
    pub max_speed_mps: f32,
}

impl PlcSection {
    fn steer() -> f32 {
        180.0
    }
    fn speed() -> f32 {
        5.0
    }
}

/// `[camera]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// A GenICam id or address, a V4L2 node, a folder of images, a recording.
    pub device: String,
    /// Mono8, Mono10, Mono12 or Mono16.
    pub pixel_format: Option<String>,
    /// Exposure time, µs.
    pub exposure_us: Option<f64>,
    /// Analogue gain, dB.
    pub gain_db: Option<f64>,
    /// Frame rate, Hz.
    pub frame_rate_hz: Option<f64>,
    /// free-run, line1 or software.
    pub trigger: Option<String>,
    /// Sensor window [X, Y, WIDTH, HEIGHT], pixels.
    pub window: Option<[u32; 4]>,
    /// GigE Vision packet size, bytes.
    pub packet_size: Option<u32>,
    /// GigE Vision socket buffer, bytes.
    pub socket_buffer_bytes: Option<u32>,
    /// Image folders without times.csv: their rate, Hz.
    pub rate_hz: Option<f64>,
    /// Folders and recordings: start again at the end.
    #[serde(default, rename = "loop")]
    pub looped: bool,
    /// Keep the LEDs' peak below saturation.
    #[serde(default)]
    pub exposure_control: bool,
    /// The exposure controller's limits, µs.
    #[serde(default = "CameraSection::limits")]
    pub exposure_limits_us: [f64; 2],
    /// A sensor window [WIDTH, HEIGHT] that follows the target.
    pub follow_window: Option<[u32; 2]>,
    /// End of exposure to first packet, µs.
    #[serde(default)]
    pub latency_us: f64,
    /// `start` or `end` of the exposure.
    #[serde(default = "CameraSection::latch")]
    pub timestamp_latch: String,
    /// No frame for this long: reopen, s.
    #[serde(default = "CameraSection::stall")]
    pub stall_s: f64,
    /// The largest frame, MiB.
    #[serde(default = "CameraSection::mib")]
    pub max_frame_mib: u64,
}

impl CameraSection {
    fn limits() -> [f64; 2] {
        [20.0, 20_000.0]
    }
    fn latch() -> String {
        "start".into()
    }
    fn stall() -> f64 {
        2.0
    }
    fn mib() -> u64 {
        10
    }
}

/// `[vision]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionSection {
    /// camera.toml (intrinsics; default the reference camera).
    pub camera: Option<PathBuf>,
    /// target.toml, or a targets.toml of the hall's targets (docs/targets.md); default the
    /// reference target T1 (id 1).
    pub target: Option<PathBuf>,
    /// calibration.toml (default neutral).
    pub calibration: Option<PathBuf>,
    /// The platform's angle step, degrees.
    #[serde(default = "VisionSection::step")]
    pub platform_step_deg: f64,
}

impl VisionSection {
    fn step() -> f64 {
        0.01
    }
}

/// `[fusion]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionSection {
    /// Output rate, Hz.
    #[serde(default = "FusionSection::rate")]
    pub rate_hz: f64,
    /// The rotation centre forward and left of the control centre, mm.
    pub rotation_centre_mm: Option<[f64; 2]>,
    /// Or calibration.toml with `rotation_centre_body_mm`.
    pub calibration: Option<PathBuf>,
    /// Mount vibration, position σ mm.
    #[serde(default)]
    pub vision_vibration_mm: f64,
    /// Mount vibration, yaw σ degrees.
    #[serde(default)]
    pub vision_vibration_deg: f64,
    /// The distance from the target the vibration was measured at, m (`calibrate vibration`'s
    /// standstill): frames of the `[vision]` targets are given it grown to their distance and
    /// view angle. 0 (the default): the same at every distance.
    #[serde(default)]
    pub vision_vibration_at_m: f64,
    /// [SHARE, TAU_S] of vision's correlated error.
    #[serde(default)]
    pub vision_correlation: [f64; 2],
    /// [POS_MM, YAW_DEG] per √s.
    pub process_noise: Option<[f64; 2]>,
    /// Tyre scale error range, %.
    #[serde(default = "FusionSection::tyre")]
    pub tyre_scale_range_pct: f64,
    /// A back camera's chain (`[fusion.back]`): its `vision/pose` (camera 1) is fused too.
    pub back: Option<BackChainSection>,
}

/// `[fusion.back]`: the back camera's chain, calibrated as the front one is.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BackChainSection {
    /// Its rotation centre forward and left of the control centre, mm (negative: behind).
    pub rotation_centre_mm: Option<[f64; 2]>,
    /// Or the back chain's calibration.toml with `rotation_centre_body_mm`.
    pub calibration: Option<PathBuf>,
    /// Its mount's vibration, position σ mm.
    #[serde(default)]
    pub vision_vibration_mm: f64,
    /// … yaw σ degrees.
    #[serde(default)]
    pub vision_vibration_deg: f64,
    /// … measured this far from the target, m (0: the same at every distance).
    #[serde(default)]
    pub vision_vibration_at_m: f64,
    /// [SHARE, TAU_S] of its vision's correlated error.
    #[serde(default)]
    pub vision_correlation: [f64; 2],
    /// [MM, DEG]: how far the two chains' calibrations may disagree (σ, position per axis and
    /// yaw), the prior of their relation as the fusion estimates it online; [0, 0] takes the
    /// calibrations at their word (docs/fusion.md).
    #[serde(default = "BackChainSection::relation")]
    pub relation_sd: [f64; 2],
}

/// Checks the prior of the relation between the chains: both off, or both positive and no
/// larger than a calibration could be off (`key` names it in errors).
fn relation_sd(key: &'static str, [mm, deg]: [f64; 2]) -> Result<[f64; 2], KeyError> {
    let off = mm == 0.0 && deg == 0.0;
    let on = mm > 0.0 && mm <= 100.0 && deg > 0.0 && deg <= 5.0;
    if !(off || on) {
        return Err(key_err(
            key,
            format!(
                "{mm}, {deg}: give 0, 0 (off) or a position σ in 0–100 mm and a yaw σ in 0–5 deg, both above 0"
            ),
        ));
    }
    Ok([mm, deg])
}

/// Checks a chain's vibration and correlation (`prefix` names the keys in errors).
fn chain_noise(
    prefix: &'static [&'static str; 3],
    mm: f64,
    deg: f64,
    correlation: [f64; 2],
) -> Result<VisionCorrelation, KeyError> {
    within(prefix[0], mm, 0.0, 1000.0)?;
    within(prefix[1], deg, 0.0, 1000.0)?;
    let [share, tau_s] = correlation;
    if !((0.0..=1.0).contains(&share) && tau_s.is_finite() && (0.0..=60.0).contains(&tau_s)) {
        return Err(key_err(
            prefix[2],
            format!("wants SHARE (0..1), TAU_S (0..60 s), not {share}, {tau_s}"),
        ));
    }
    Ok(VisionCorrelation { share, tau_s })
}

/// A chain's rotation centre on the AGV: `rotation_centre_mm`, or the `calibration` file's
/// (resolved against `base`), or `default` when neither is given (`keys` name the two in
/// errors; none: one of them is required).
fn mounting_of(
    keys: [&'static str; 2],
    rotation_centre_mm: Option<[f64; 2]>,
    calibration: Option<&Path>,
    default: Option<[f64; 2]>,
    base: &Path,
) -> Result<agvloc_fusion::mounting::Mounting, KeyError> {
    let [rc_key, file_key] = keys;
    match (calibration, rotation_centre_mm.or(default)) {
        (Some(_), Some(_)) if rotation_centre_mm.is_some() => Err(key_err(
            rc_key,
            "give rotation_centre_mm or calibration, not both",
        )),
        (Some(p), _) => {
            let p = resolve(base, p);
            let c = agvloc_fusion::files::load_calibration(&p)
                .map_err(|e| key_err(file_key, e.to_string()))?;
            match c.rotation_centre_body_m {
                Some(b) => Ok(agvloc_fusion::mounting::Mounting {
                    rotation_centre_body_m: b,
                }),
                None => Err(key_err(
                    file_key,
                    format!(
                        "{}: no rotation_centre_body_mm (run `agvloc calibrate control-centre` first)",
                        p.display()
                    ),
                )),
            }
        }
        (None, Some([x, y])) => {
            within(rc_key, x, -20_000.0, 20_000.0)?;
            within(rc_key, y, -20_000.0, 20_000.0)?;
            Ok(agvloc_fusion::node::mounting_from_mm(x, y))
        }
        (None, None) => Err(key_err(
            rc_key,
            "needs rotation_centre_mm (or calibration: the chain's calibration.toml)",
        )),
    }
}

impl BackChainSection {
    fn relation() -> [f64; 2] {
        agvloc_fusion::relation::DEFAULT_PRIOR_SD
    }

    /// The chain's settings; its calibration file is resolved against `base`.
    pub fn settings(&self, base: &Path) -> Result<agvloc_fusion::node::ChainSettings, KeyError> {
        let mounting = mounting_of(
            ["back.rotation_centre_mm", "back.calibration"],
            self.rotation_centre_mm,
            self.calibration.as_deref(),
            None,
            base,
        )?;
        let vision_correlation = chain_noise(
            &[
                "back.vision_vibration_mm",
                "back.vision_vibration_deg",
                "back.vision_correlation",
            ],
            self.vision_vibration_mm,
            self.vision_vibration_deg,
            self.vision_correlation,
        )?;
        Ok(agvloc_fusion::node::ChainSettings {
            mounting,
            vision_vibration_mm: self.vision_vibration_mm,
            vision_vibration_deg: self.vision_vibration_deg,
            vision_vibration_at_m: at_distance(
                "back.vision_vibration_at_m",
                self.vision_vibration_at_m,
            )?,
            vision_correlation,
            relation_sd: relation_sd("back.relation_sd", self.relation_sd)?,
        })
    }
}

impl Default for FusionSection {
    fn default() -> Self {
        Self {
            rate_hz: Self::rate(),
            rotation_centre_mm: None,
            calibration: None,
            vision_vibration_mm: 0.0,
            vision_vibration_deg: 0.0,
            vision_vibration_at_m: 0.0,
            vision_correlation: [0.0, 0.0],
            process_noise: None,
            tyre_scale_range_pct: Self::tyre(),
            back: None,
        }
    }
}

impl FusionSection {
    fn rate() -> f64 {
        10.0
    }
    fn tyre() -> f64 {
        3.0
    }
}

/// A key's problem: which key of the section, and what.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyError {
    /// The key (its line is looked up in the file).
    pub key: &'static str,
    /// What is wrong.
    pub message: String,
}

fn key_err(key: &'static str, message: impl Into<String>) -> KeyError {
    KeyError {
        key,
        message: message.into(),
    }
}

fn within(key: &'static str, v: f64, lo: f64, hi: f64) -> Result<f64, KeyError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(key_err(key, format!("{v} is outside {lo} ..= {hi}")))
    }
}

/// A vibration's measuring distance: 0 (not grown with distance) or 1–30 m, the distances a
/// standstill can see a target from.
fn at_distance(key: &'static str, v: f64) -> Result<f64, KeyError> {
    if v == 0.0 || (v.is_finite() && (1.0..=30.0).contains(&v)) {
        return Ok(v);
    }
    Err(key_err(
        key,
        format!("{v}: 0 (the same at every distance) or the standstill's distance, 1 ..= 30 m"),
    ))
}

/// Resolves a path of the file relative to its folder.
fn resolve(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

impl FusionSection {
    /// The fusion node's configuration; files are resolved against `base`.
    pub fn node_config(&self, base: &Path) -> Result<FusionConfig, KeyError> {
        within("rate_hz", self.rate_hz, 10.0, 1000.0)?;
        let mounting = mounting_of(
            ["rotation_centre_mm", "calibration"],
            self.rotation_centre_mm,
            self.calibration.as_deref(),
            Some([2830.0, 0.0]),
            base,
        )?;
        let vision_correlation = chain_noise(
            &[
                "vision_vibration_mm",
                "vision_vibration_deg",
                "vision_correlation",
            ],
            self.vision_vibration_mm,
            self.vision_vibration_deg,
            self.vision_correlation,
        )?;
        let tyre = within("tyre_scale_range_pct", self.tyre_scale_range_pct, 0.0, 20.0)?;
        let mut estimator = agvloc_fusion::estimator::EstimatorConfig::default();
        estimator.scale.estimate = tyre > 0.0;
        estimator.scale.initial_sd = tyre / 100.0;
        if let Some([pos_mm, yaw_deg]) = self.process_noise {
            within("process_noise", pos_mm, 1e-6, 1000.0)?;
            within("process_noise", yaw_deg, 1e-8, 10.0)?;
            let p = pos_mm * 1e-3;
            estimator.process_sd_per_sqrt_s = [p, p, yaw_deg.to_radians()];
        }
        Ok(NodeSettings {
            rate_hz: self.rate_hz,
            mounting,
            vision_vibration_mm: self.vision_vibration_mm,
            vision_vibration_deg: self.vision_vibration_deg,
            vision_vibration_at_m: at_distance(
                "vision_vibration_at_m",
                self.vision_vibration_at_m,
            )?,
            vision_correlation,
            estimator,
            // Without `[fusion.back]` a back camera's poses are refused and counted
            // (docs/targets.md, "Two cameras").
            back: self.back.as_ref().map(|b| b.settings(base)).transpose()?,
        }
        .config())
    }
}

/// What the vision node is built from, loaded and checked.
#[derive(Debug, Clone)]
pub struct VisionSetup {
    /// The camera's intrinsics.
    pub camera: Camera,
    /// The targets (one, id 1, for a `target.toml`).
    pub targets: TargetSet,
    /// The calibration's vision part.
    pub calibration: Calibration,
    /// The platform's angle step, rad.
    pub platform_step_rad: f64,
    /// Its camera chain.
    pub chain: Chain,
}

impl VisionSection {
    /// Loads its files (relative to `base`) and checks its values.
    pub fn setup(&self, base: &Path) -> Result<VisionSetup, KeyError> {
        let camera = match &self.camera {
            Some(p) => agvloc_fusion::files::load_camera(&resolve(base, p))
                .map_err(|e| key_err("camera", e.to_string()))?,
            None => Camera::default(),
        };
        let targets = match &self.target {
            Some(p) => agvloc_fusion::files::load_targets(&resolve(base, p))
                .map_err(|e| key_err("target", e.to_string()))?,
            None => TargetSet::single(Target::default()),
        };
        let calibration = match &self.calibration {
            Some(p) => {
                agvloc_fusion::files::load_calibration(&resolve(base, p))
                    .map_err(|e| key_err("calibration", e.to_string()))?
                    .vision
            }
            None => Calibration::default(),
        };
        let step = within("platform_step_deg", self.platform_step_deg, 0.0, 10.0)?;
        Ok(VisionSetup {
            camera,
            targets,
            calibration,
            platform_step_rad: step.to_radians(),
            chain: Chain::Front,
        })
    }
}

impl VisionSetup {
    /// The vision core.
    pub fn core(&self) -> agvloc_fusion::vision_node::VisionCore {
        agvloc_fusion::vision_node::VisionCore::new(
            self.camera,
            self.targets.clone(),
            self.calibration,
            VisionConfig::default(),
            self.platform_step_rad,
        )
    }
}

/// The PLC node's settings, checked.
#[derive(Debug, Clone)]
pub struct PlcSetup {
    /// Where to listen.
    pub listen: Listen,
    /// Who may send.
    pub allowed: AllowedSources,
    /// The wheel geometry.
    pub geometry: Option<Geometry>,
    /// Plausibility limits.
    pub limits: Limits,
}

impl PlcSection {
    /// Checks the values and loads the geometry (relative to `base`).
    pub fn setup(&self, base: &Path) -> Result<PlcSetup, KeyError> {
        let listen: Listen = self.listen.parse().map_err(|e| key_err("listen", e))?;
        let (Listen::Udp(at) | Listen::Tcp(at)) = listen;
        if self.allow_source.is_empty() && !at.ip().is_loopback() {
            tracing::warn!(
                "[plc] listens on {at} for telegrams from any sender: set allow_source to the PLC's address"
            );
        }
        let geometry = match &self.geometry {
            Some(p) => Some(
                agvloc_plc::geometry::load(&resolve(base, p))
                    .map_err(|e| key_err("geometry", e.to_string()))?,
            ),
            None => None,
        };
        within("max_steer_deg", f64::from(self.max_steer_deg), 1e-3, 360.0)?;
        within("max_speed_mps", f64::from(self.max_speed_mps), 1e-3, 100.0)?;
        Ok(PlcSetup {
            listen,
            allowed: AllowedSources(self.allow_source.clone()),
            geometry,
            limits: Limits {
                max_steer_deg: self.max_steer_deg,
                max_speed_mps: self.max_speed_mps,
            },
        })
    }
}

/// The platform node's settings, checked.
#[derive(Debug, Clone)]
pub struct PlatformSetup {
    /// The port.
    pub source: SerialSource,
    /// The head.
    pub head: agvloc_platform::HeadSettings,
    /// Whether to track.
    pub track: bool,
    /// The head's pan speed at speed 0x3F, deg/s.
    pub pan_speed_dps: f64,
    /// Whether to hand over between targets.
    pub handover: bool,
    /// Its camera chain.
    pub chain: Chain,
}

impl PlatformSection {
    /// Checks the values.
    pub fn setup(&self) -> Result<PlatformSetup, KeyError> {
        let [lo, hi] = self.limits_deg;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi && hi < 360.0) {
            return Err(key_err(
                "limits_deg",
                "soft limits must satisfy 0 ≤ min < max < 360",
            ));
        }
        let ack = match self.ack.as_str() {
            "auto" => agvloc_platform::AckMode::Auto,
            "always" => agvloc_platform::AckMode::Always,
            "never" => agvloc_platform::AckMode::Never,
            other => return Err(key_err("ack", format!("`{other}`: auto, always or never"))),
        };
        if !(1..=10_000).contains(&self.reply_timeout_ms) {
            return Err(key_err("reply_timeout_ms", "1 to 10000 ms"));
        }
        baud_ok(self.baud)?;
        if !(self.pan_speed_dps.is_finite() && (0.1..=1000.0).contains(&self.pan_speed_dps)) {
            return Err(key_err("pan_speed_dps", "0.1 to 1000 deg/s"));
        }
        Ok(PlatformSetup {
            source: SerialSource::Port(self.port.clone(), self.baud),
            head: agvloc_platform::HeadSettings {
                address: self.address,
                ack,
                limits_deg: (lo, hi),
                reply_timeout: std::time::Duration::from_millis(self.reply_timeout_ms),
            },
            track: self.track,
            pan_speed_dps: self.pan_speed_dps,
            handover: self.handover,
            chain: Chain::Front,
        })
    }
}

fn baud_ok(baud: u32) -> Result<(), KeyError> {
    if (300..=4_000_000).contains(&baud) {
        Ok(())
    } else {
        Err(key_err("baud", format!("{baud}: 300 to 4000000")))
    }
}

impl ImuSection {
    /// Checks the values.
    pub fn setup(&self) -> Result<(SerialSource, agvloc_imu::ImuSettings), KeyError> {
        baud_ok(self.baud)?;
        if !(1..=2000).contains(&self.rate_hz) {
            return Err(key_err(
                "rate_hz",
                format!("{}: 1 to 2000 Hz", self.rate_hz),
            ));
        }
        Ok((
            SerialSource::Port(self.port.clone(), self.baud),
            agvloc_imu::ImuSettings {
                configure: !self.passive,
                rate_hz: self.rate_hz,
                ..Default::default()
            },
        ))
    }
}

/// The camera node's settings, checked.
#[derive(Debug, Clone)]
pub struct CameraSetup {
    /// The device.
    pub spec: DeviceSpec,
    /// Folder and recording options.
    pub files: FileOptions,
    /// The node's configuration.
    pub node: CameraConfig,
    /// The largest frame, bytes.
    pub max_frame_bytes: usize,
    /// Its camera chain.
    pub chain: Chain,
}

impl CameraSection {
    /// Checks the values.
    pub fn setup(&self, base: &Path) -> Result<CameraSetup, KeyError> {
        // A folder or recording named relative to the file is taken from the file's folder
        // (never from the daemon's working directory, `/` under systemd).
        let beside = resolve(base, Path::new(&self.device));
        let device = if !Path::new(&self.device).is_absolute() && beside.exists() {
            beside.display().to_string()
        } else {
            self.device.clone()
        };
        let mut spec = DeviceSpec::parse(&device).map_err(|e| key_err("device", e))?;
        if let DeviceSpec::Sequence(p) | DeviceSpec::Replay(p) = &mut spec {
            *p = resolve(base, p);
        }
        let pixel_format = match &self.pixel_format {
            Some(n) => Some(agvloc_camera::pixel_format_code(n).ok_or_else(|| {
                key_err(
                    "pixel_format",
                    format!("`{n}`: Mono8, Mono10, Mono12 or Mono16"),
                )
            })?),
            None => None,
        };
        let trigger = self
            .trigger
            .as_deref()
            .map(str::parse::<Trigger>)
            .transpose()
            .map_err(|e| key_err("trigger", e))?;
        let settings = Settings {
            pixel_format,
            roi: self.window.map(|[x, y, width, height]| Roi {
                x,
                y,
                width,
                height,
            }),
            exposure_us: self.exposure_us,
            gain_db: self.gain_db,
            frame_rate_hz: self.frame_rate_hz,
            trigger,
            packet_size: self.packet_size,
            socket_buffer_bytes: self.socket_buffer_bytes,
        };
        settings.validate().map_err(|e| key_err("device", e))?;
        if let Some(r) = self.rate_hz {
            within("rate_hz", r, 1e-3, 10_000.0)?;
        }
        let exposure = if self.exposure_control {
            let [min_us, max_us] = self.exposure_limits_us;
            let cfg = ExposureConfig {
                min_us,
                max_us,
                ..ExposureConfig::default()
            };
            cfg.validate()
                .map_err(|e| key_err("exposure_limits_us", e))?;
            Some(cfg)
        } else {
            None
        };
        if let Some([w, h]) = self.follow_window {
            if w == 0 || h == 0 || w > 65_536 || h > 65_536 {
                return Err(key_err("follow_window", "[WIDTH, HEIGHT], 1 to 65536 px"));
            }
        }
        within("latency_us", self.latency_us, 0.0, 1e6)?;
        let stall = within("stall_s", self.stall_s, 1e-3, 86_400.0)?;
        let latch: Latch = self
            .timestamp_latch
            .parse()
            .map_err(|e| key_err("timestamp_latch", e))?;
        if !(1..=512).contains(&self.max_frame_mib) {
            return Err(key_err("max_frame_mib", "1 to 512 MiB"));
        }
        Ok(CameraSetup {
            spec,
            files: FileOptions {
                rate_hz: self.rate_hz,
                looped: self.looped,
                as_fast_as_possible: false,
                frames_topic: None,
            },
            node: CameraConfig {
                latch,
                settings,
                exposure,
                window: self.follow_window.map(|[w, h]| (w, h)),
                latency_us: self.latency_us,
                stall_ms: stall * 1e3,
                ..CameraConfig::default()
            },
            max_frame_bytes: (self.max_frame_mib << 20) as usize,
            chain: Chain::Front,
        })
    }
}

/// A node to start, with its settings checked.
#[derive(Debug, Clone)]
pub enum NodeSpec {
    /// The platform node.
    Platform(PlatformSetup, Option<crate::nodes::serial::Tracking>),
    /// The IMU node.
    Imu(SerialSource, agvloc_imu::ImuSettings),
    /// The PLC node.
    Plc(PlcSetup),
    /// The camera node.
    Camera(CameraSetup),
    /// The vision node.
    Vision(VisionSetup),
    /// The fusion node, and where the `[vision]` targets stand (each with its facing, or its
    /// LEDs' normal), for the vibration at distance.
    Fusion(FusionConfig, Vec<agvloc_fusion::handover::Placement>),
    /// The gateway.
    Gateway(GatewayConfig),
    /// The black box.
    BlackBox(BlackBoxSettings),
    /// A recording's device topics, re-published (in place of the device nodes).
    Replay(ReplaySetup),
}

/// What the replay node of [`Plan::replaying`] plays, and for whom.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplaySetup {
    /// The recording (or a folder of them).
    pub file: PathBuf,
    /// 1 real time, 0 as fast as taken.
    pub speed: f64,
    /// The largest frame, bytes.
    pub max_frame_bytes: usize,
    /// The plan's nodes that take its topics (vision, fusion): the replay starts once each
    /// has reported on `health` (they start beside it), so that nothing is played to nobody.
    pub consumers: Vec<&'static str>,
}

impl Plan {
    /// The same system on a recording: the device nodes (and the black box) give way to a
    /// replay of what they published in `file`, at `speed`; vision and fusion run as
    /// configured, the gateway on `gateway_bind` (never the PLC's address: a replay must not
    /// reach the PLC) with its command block closed.
    pub fn replaying(mut self, file: &Path, speed: f64, gateway_bind: SocketAddr) -> Self {
        // The largest frame of either camera (one replay publishes both chains' frames).
        let max_frame = self
            .nodes
            .iter()
            .filter_map(|(_, s)| match s {
                NodeSpec::Camera(c) => Some(c.max_frame_bytes),
                _ => None,
            })
            .max()
            .unwrap_or(10 << 20);
        self.nodes
            .retain(|(n, _)| matches!(*n, "vision" | "back-vision" | "fusion" | "gateway"));
        // Those that take the replayed topics: the visions (frames, the head's state) and the
        // fusion (odometry, IMU, the gateway's commands). The gateway takes none of them.
        let consumers = self
            .nodes
            .iter()
            .filter(|(_, s)| matches!(s, NodeSpec::Vision(_) | NodeSpec::Fusion(..)))
            .map(|(n, _)| *n)
            .collect();
        for (_, spec) in &mut self.nodes {
            if let NodeSpec::Gateway(g) = spec {
                g.bind = gateway_bind;
                g.writes_enabled = false;
            }
        }
        self.nodes.insert(
            0,
            (
                "replay",
                NodeSpec::Replay(ReplaySetup {
                    file: file.to_path_buf(),
                    speed,
                    max_frame_bytes: max_frame,
                    consumers,
                }),
            ),
        );
        self
    }
}

/// The system: the domain, the policy and the nodes, checked.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The bus domain.
    pub domain: String,
    /// The restart policy.
    pub policy: RestartPolicy,
    /// The nodes by name, in the order they start.
    pub nodes: Vec<(&'static str, NodeSpec)>,
}

/// The 1-based line of `key` in `[section]` of `text` (the section's header line when the key
/// is not written; 1 when neither is).
pub fn line_of(text: &str, section: &str, key: &str) -> usize {
    // A key of a sub-table (`back.rotation_centre_mm` of `[fusion]`) is in `[fusion.back]`.
    let sub;
    let (section, key) = match key.trim().rsplit_once('.') {
        Some((table, k)) => {
            sub = format!("{section}.{table}");
            (sub.as_str(), k)
        }
        None => (section, key),
    };
    let key = key.trim();
    let mut in_section = section.is_empty();
    let mut header = None;
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.starts_with('[') {
            in_section = l.trim_start_matches('[').trim_end_matches(']').trim() == section;
            if in_section {
                header = Some(i + 1);
            }
            continue;
        }
        if in_section && !key.is_empty() {
            let name = l.split('=').next().unwrap_or("").trim();
            if name == key {
                return i + 1;
            }
        }
    }
    header.unwrap_or(1)
}

/// Parses and checks `agvloc.toml`'s `text`; `path` names it and its folder resolves the
/// files it names.
pub fn plan(text: &str, path: &Path) -> Result<Plan, ConfigError> {
    let name = path.display().to_string();
    let base = path.parent().unwrap_or(Path::new("."));
    let file: RunFile = agvloc_fusion::files::parse_toml(text, &name).map_err(|e| match e {
        agvloc_fusion::files::FileError::Syntax {
            path,
            line,
            message,
            ..
        } => ConfigError {
            path,
            line,
            message,
        },
        other => ConfigError {
            path: name.clone(),
            line: 1,
            message: other.to_string(),
        },
    })?;
    let at = |section: &str, e: KeyError| ConfigError {
        path: name.clone(),
        line: line_of(text, section, e.key),
        message: format!("[{section}] {}: {}", e.key, e.message),
    };
    file.supervision.validate().map_err(|m| ConfigError {
        path: name.clone(),
        line: line_of(text, "supervision", m.split(' ').next().unwrap_or("")),
        message: format!("[supervision] {m}"),
    })?;
    let domain = file.domain.clone().unwrap_or_else(|| "agvloc".to_owned());
    if domain.is_empty()
        || domain.len() > 64
        || !domain
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(ConfigError {
            path: name.clone(),
            line: line_of(text, "", "domain"),
            message: format!("domain `{domain}`: 1–64 letters, digits, - or _"),
        });
    }
    let mut nodes = Vec::new();
    if let Some(b) = &file.blackbox {
        let mut b = b.clone();
        b.dir = resolve(base, &b.dir);
        b.validate().map_err(|m| ConfigError {
            path: name.clone(),
            line: line_of(text, "blackbox", m.split(' ').next().unwrap_or("")),
            message: format!("[blackbox] {m}"),
        })?;
        if !crate::nodes::blackbox::writable(&b.dir) {
            return Err(ConfigError {
                path: name.clone(),
                line: line_of(text, "blackbox", "dir"),
                message: format!(
                    "[blackbox] dir: {} cannot be written by this user (under systemd: \
                     ReadWritePaths= and the service user's permissions)",
                    b.dir.display()
                ),
            });
        }
        // First: it records the others' start.
        nodes.push(("blackbox", NodeSpec::BlackBox(b)));
    }
    // The camera chains: the front one's platform first (its servo), then the IMU and the PLC,
    // then the front camera and vision, then the back chain's nodes.
    let back = file.back.clone().unwrap_or_default();
    let sections = |chain: Chain| match chain {
        Chain::Front => (&file.platform, &file.camera, &file.vision),
        Chain::Back => (&back.platform, &back.camera, &back.vision),
    };
    let fusion = match &file.fusion {
        Some(f) => Some(f.node_config(base).map_err(|e| at("fusion", e))?),
        None => None,
    };
    if back.vision.is_some() && fusion.as_ref().is_some_and(|f| f.back.is_none()) {
        return Err(ConfigError {
            path: name.clone(),
            line: line_of(text, "back.vision", ""),
            message: "[back.vision] needs [fusion.back] (the back chain's rotation centre and \
                      vibration): without it the fusion refuses camera 1's poses"
                .into(),
        });
    }
    // The two chains' devices are their own: one head or camera driven by two nodes would
    // fight.
    let same = |section: &str, key: &'static str, what: &str| ConfigError {
        path: name.clone(),
        line: line_of(text, section, key),
        message: format!(
            "[{section}] {key}: the front chain's {what} too; each camera chain has its own"
        ),
    };
    if let (Some(f), Some(b)) = (&file.platform, &back.platform) {
        if f.port == b.port {
            return Err(same("back.platform", "port", "head"));
        }
    }
    let mut visions = Vec::new();
    for chain in Chain::ALL {
        let (_, _, v) = sections(chain);
        let section = section_name(chain, "vision");
        visions.push(match v {
            Some(v) => Some(VisionSetup {
                chain,
                ..v.setup(base).map_err(|e| at(&section, e))?
            }),
            None => None,
        });
    }
    // One chain's platform node, and its camera and vision nodes.
    type ChainNodes = (
        Option<(&'static str, NodeSpec)>,
        Vec<(&'static str, NodeSpec)>,
    );
    let chain_nodes = |chain: Chain| -> Result<ChainNodes, ConfigError> {
        let (platform, camera, _) = sections(chain);
        let vision = visions[chain.camera_id() as usize].as_ref();
        let platform = match platform {
            Some(p) => {
                let section = section_name(chain, "platform");
                let setup = PlatformSetup {
                    chain,
                    ..p.setup().map_err(|e| at(&section, e))?
                };
                // The back platform gives way to the front camera (a fixed priority).
                let other = (chain == Chain::Back && visions[0].is_some()).then_some(Chain::Front);
                let track = tracking(&setup, vision, fusion.as_ref(), other)
                    .map_err(|m| at(&section, key_err("handover", m)))?;
                Some((chain.node("platform"), NodeSpec::Platform(setup, track)))
            }
            None => None,
        };
        let mut rest = Vec::new();
        if let Some(c) = camera {
            let setup = CameraSetup {
                chain,
                ..c.setup(base)
                    .map_err(|e| at(&section_name(chain, "camera"), e))?
            };
            rest.push((chain.node("camera"), NodeSpec::Camera(setup)));
        }
        if let Some(v) = vision {
            rest.push((chain.node("vision"), NodeSpec::Vision(v.clone())));
        }
        Ok((platform, rest))
    };
    let (front_platform, front_rest) = chain_nodes(Chain::Front)?;
    let (back_platform, back_rest) = chain_nodes(Chain::Back)?;
    // A device camera (not a folder or a recording, which both may read) is one chain's.
    let camera_of = |rest: &[(&'static str, NodeSpec)]| {
        rest.iter().find_map(|(_, n)| match n {
            NodeSpec::Camera(c)
                if !matches!(c.spec, DeviceSpec::Sequence(_) | DeviceSpec::Replay(_)) =>
            {
                Some(c.spec.clone())
            }
            _ => None,
        })
    };
    if let (Some(f), Some(b)) = (camera_of(&front_rest), camera_of(&back_rest)) {
        if f == b {
            return Err(same("back.camera", "device", "camera"));
        }
    }
    nodes.extend(front_platform);
    if let Some(s) = &file.imu {
        let (src, settings) = s.setup().map_err(|e| at("imu", e))?;
        nodes.push(("imu", NodeSpec::Imu(src, settings)));
    }
    if let Some(s) = &file.plc {
        let setup = s.setup(base).map_err(|e| at("plc", e))?;
        nodes.push(("plc", NodeSpec::Plc(setup)));
    }
    nodes.extend(front_rest);
    nodes.extend(back_platform);
    nodes.extend(back_rest);
    if let Some(c) = fusion {
        // The hall's targets, where the fusion measures each frame's sight: both chains' vision
        // must name the same ones (one hall, one placement per id).
        let sights: Vec<_> = visions
            .iter()
            .flatten()
            .map(|v| (v.chain, v.targets.sights()))
            .collect();
        if let [(_, front), (back_chain, back)] = &sights[..] {
            if front != back {
                return Err(ConfigError {
                    path: name.clone(),
                    line: line_of(text, &section_name(*back_chain, "vision"), "target"),
                    message: "[back.vision] target: not the same targets as [vision]'s; the \
                              fusion measures both cameras' frames against one hall's placements"
                        .into(),
                });
            }
        }
        let placements = sights
            .into_iter()
            .next()
            .map(|(_, p)| p)
            .unwrap_or_default();
        // A vibration to grow with distance needs the targets to measure it against.
        let grows = [
            ("vision_vibration_at_m", c.vision_vibration_at_m),
            (
                "back.vision_vibration_at_m",
                c.back.map_or(0.0, |b| b.vision_vibration_at_m),
            ),
        ];
        if let Some((key, _)) = grows.iter().find(|(_, v)| *v > 0.0) {
            if placements.is_empty() {
                return Err(ConfigError {
                    path: name.clone(),
                    line: line_of(text, "fusion", key),
                    message: format!(
                        "[fusion] {key}: needs [vision] with the hall's targets, to measure each \
                         frame's distance against"
                    ),
                });
            }
        }
        nodes.push(("fusion", NodeSpec::Fusion(c, placements)));
    }
    if let Some(g) = &file.gateway {
        g.validate(&name).map_err(|e| ConfigError {
            path: name.clone(),
            line: line_of(text, "gateway", ""),
            message: format!("[gateway] {e}"),
        })?;
        nodes.push(("gateway", NodeSpec::Gateway(g.clone())));
    }
    if nodes.is_empty() {
        return Err(ConfigError {
            path: name,
            line: 1,
            message: "no node to run: add a section ([camera], [vision], [fusion], …)".into(),
        });
    }
    Ok(Plan {
        domain,
        policy: file.supervision,
        nodes,
    })
}

/// The section of `chain`'s part `part` (`platform` → `platform` or `back.platform`).
fn section_name(chain: Chain, part: &str) -> String {
    match chain {
        Chain::Front => part.to_owned(),
        Chain::Back => format!("back.{part}"),
    }
}

/// How a platform node tracks: its chain's vision's camera for the servo, and with hand-over
/// the targets, the chain's rotation centre (the fusion's front or back mounting) and
/// calibration, and the other camera to give way to; or why it cannot.
fn tracking(
    setup: &PlatformSetup,
    vision: Option<&VisionSetup>,
    fusion: Option<&FusionConfig>,
    other: Option<Chain>,
) -> Result<Option<crate::nodes::serial::Tracking>, String> {
    // The servo's camera is the vision's.
    let camera = vision.map_or_else(Camera::default, |v| v.camera);
    let aim = if setup.handover {
        let vision_section = section_name(setup.chain, "vision");
        if !setup.track {
            return Err("needs track = true (the hand-over points the servo)".into());
        }
        let Some(v) = vision else {
            return Err(format!(
                "needs [{vision_section}] with the hall's targets.toml"
            ));
        };
        let targets = v.targets.placements().map_err(|id| {
            format!(
                "needs every target's facing_deg in [{vision_section}] target: target {id} has none"
            )
        })?;
        let Some(f) = fusion else {
            return Err("needs [fusion] (its rotation centre, and the pose it aims from)".into());
        };
        let mounting = match setup.chain {
            Chain::Front => f.mounting,
            Chain::Back => match &f.back {
                Some(b) => b.mounting,
                None => return Err("needs [fusion.back] (the back chain's rotation centre)".into()),
            },
        };
        Some(crate::nodes::serial::Aiming {
            targets,
            rotation_centre_body_m: mounting.rotation_centre_body_m,
            yaw_offset_rad: v.calibration.yaw_offset_rad,
            handover: agvloc_fusion::handover::HandoverConfig::default(),
            give_way_to: other,
        })
    } else {
        None
    };
    Ok(setup.track.then_some(crate::nodes::serial::Tracking {
        fx_px: camera.fx,
        cx_px: camera.cx,
        pan_speed_dps: setup.pan_speed_dps,
        aim,
    }))
}

/// Reads and checks the file at `path`.
pub fn load(path: &Path) -> Result<Plan, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
        path: path.display().to_string(),
        line: 1,
        message: format!("cannot read it: {e}"),
    })?;
    plan(&text, path)
}

impl NodeSpec {
    /// Builds the node on a bus: what a supervisor's thread calls (again after a failure).
    pub fn factory(&self) -> Factory {
        use crate::nodes;
        use agvloc_bus::clock::{Clock, MonotonicClock};
        let host: Arc<dyn Clock> = Arc::new(MonotonicClock);
        match self.clone() {
            NodeSpec::Platform(s, track) => Arc::new(move |bus| {
                use agvloc_bus::topic::{RawPlatformTopic, SliceTopic};
                let raw = s.chain.topic(RawPlatformTopic::NAME);
                let l = s
                    .source
                    .open_at::<RawPlatformTopic>(raw, Some(bus), host.clone())?;
                let head = agvloc_platform::PelcoHead::new(l.link, s.head);
                Ok(Box::new(nodes::serial::PlatformNode::new(
                    bus,
                    head,
                    l.clock,
                    l.replay,
                    track.clone(),
                    None,
                    s.chain,
                )?))
            }),
            NodeSpec::Imu(src, settings) => Arc::new(move |bus| {
                use agvloc_bus::topic::RawImuTopic;
                let l = src.open::<RawImuTopic>(Some(bus), host.clone())?;
                let mut imu = agvloc_imu::XbusImu::with_clock(l.link, settings, l.clock);
                imu.start()?;
                Ok(Box::new(nodes::serial::ImuNode::new(
                    bus, imu, l.replay, None,
                )?))
            }),
            NodeSpec::Plc(s) => Arc::new(move |bus| {
                let receiver = s
                    .listen
                    .bind_allowing(s.allowed.clone())
                    .map_err(|e| anyhow::anyhow!("cannot listen on {:?}: {e}", s.listen))?;
                let link = nodes::plc::PlcLink::new(receiver, s.limits, host.clone());
                Ok(Box::new(nodes::plc::PlcNode::new(
                    bus, link, s.geometry, None,
                )?))
            }),
            NodeSpec::Camera(s) => Arc::new(move |bus| {
                use agvloc_bus::topic::{CameraFrameTopic, SliceTopic};
                let (spec, mut files) = (s.spec.clone(), s.files.clone());
                // A recording as the back camera plays its back camera's frames.
                files.frames_topic = Some(s.chain.topic(CameraFrameTopic::NAME));
                let open: nodes::camera::Opener = Box::new(move || {
                    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
                    agvloc_camera::open(&spec, &files, clock)
                });
                Ok(Box::new(nodes::camera::CameraBusNode::new(
                    s.node.clone(),
                    open,
                    Some(bus),
                    s.max_frame_bytes,
                    None,
                    s.chain,
                )?))
            }),
            NodeSpec::Vision(v) => Arc::new(move |bus| {
                Ok(Box::new(nodes::vision::VisionNode::new(
                    bus,
                    v.core(),
                    None,
                    v.chain,
                )?))
            }),
            NodeSpec::Fusion(c, placements) => Arc::new(move |bus| {
                Ok(Box::new(
                    nodes::fusion::FusionNode::new(bus, c, None, agvloc_bus::Delivery::Live)?
                        .with_placements(placements.clone()),
                ))
            }),
            NodeSpec::Gateway(g) => {
                Arc::new(move |bus| Ok(Box::new(nodes::gateway::GatewayNode::new(bus, g.clone())?)))
            }
            NodeSpec::Replay(r) => Arc::new(move |bus| {
                Ok(Box::new(
                    nodes::replay::ReplayNode::new(bus, &r.file, r.speed, r.max_frame_bytes)?
                        .for_consumers(bus, &r.consumers)?,
                ))
            }),
            NodeSpec::BlackBox(b) => Arc::new(move |bus| {
                Ok(Box::new(nodes::blackbox::BlackBoxNode::new(
                    bus,
                    b.clone(),
                )?))
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> ConfigError {
        match plan(text, Path::new("/etc/agvloc/agvloc.toml")) {
            Ok(p) => panic!("accepted: {p:?}"),
            Err(e) => e,
        }
    }

    #[test]
    fn a_whole_system_is_planned_in_start_order() {
        let p = plan(
            "domain = \"hall-7\"\n[supervision]\nmax_restarts = 3\n[platform]\nport = \"/dev/agvloc-platform\"\n\
             [imu]\nport = \"/dev/agvloc-imu\"\n[plc]\nlisten = \"udp://0.0.0.0:30100\"\nallow_source = [\"192.168.0.2\"]\n\
             [camera]\ndevice = \"192.168.10.20\"\nexposure_control = true\nfollow_window = [640, 480]\n\
             [vision]\n[fusion]\nrate_hz = 20\n[gateway]\nbind = \"0.0.0.0:502\"\n\
             [blackbox]\ndir = \"bb\"\n",
            Path::new("agvloc.toml"),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.domain, "hall-7");
        assert_eq!(p.policy.max_restarts, 3);
        let names: Vec<_> = p.nodes.iter().map(|n| n.0).collect();
        assert_eq!(
            names,
            ["blackbox", "platform", "imu", "plc", "camera", "vision", "fusion", "gateway"]
        );
    }

    #[test]
    fn a_replay_never_serves_on_the_plc_s_address() {
        let p = plan(
            "[camera]\ndevice = \"/dev/video0\"\nmax_frame_mib = 20\n[vision]\n[fusion]\n\
             [gateway]\nbind = \"0.0.0.0:502\"\nwrites_enabled = true\nwrite_allow = [\"192.168.0.2\"]\n\
             [blackbox]\ndir = \"/tmp\"\n",
            Path::new("agvloc.toml"),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let r = p.replaying(
            Path::new("incident.mcap"),
            2.0,
            "127.0.0.1:1502".parse().unwrap(),
        );
        let names: Vec<_> = r.nodes.iter().map(|n| n.0).collect();
        assert_eq!(names, ["replay", "vision", "fusion", "gateway"]);
        for (_, spec) in &r.nodes {
            match spec {
                NodeSpec::Gateway(g) => {
                    assert_eq!(g.bind.to_string(), "127.0.0.1:1502");
                    assert!(!g.writes_enabled);
                }
                NodeSpec::Replay(r) => {
                    assert_eq!((r.speed, r.max_frame_bytes), (2.0, 20 << 20));
                    // It plays once the vision and the fusion have started.
                    assert_eq!(r.consumers, ["vision", "fusion"]);
                }
                _ => {}
            }
        }
    }

    #[test]
    fn errors_name_the_file_and_the_line() {
        let e = err("[fusion]\nrate_hz = 10\nprocess_noise = [0.5, 99]\n");
        assert_eq!(
            (e.line, e.path.as_str()),
            (3, "/etc/agvloc/agvloc.toml"),
            "{e}"
        );
        assert!(e.message.contains("[fusion] process_noise"), "{e}");
        let e = err(
            "[fusion]\nrate_hz = 10\n\n[camera]\ndevice = \"x\"\ntimestamp_latch = \"middle\"\n",
        );
        assert_eq!(e.line, 6, "{e}");
        let e = err("[fusion]\nrate_hz = nan\n");
        assert_eq!(e.line, 2, "{e}");
        let e = err("[fusion]\nrate = 10\n");
        assert_eq!(e.line, 2, "unknown key: {e}");
        assert!(
            e.to_string().starts_with("/etc/agvloc/agvloc.toml:2:"),
            "{e}"
        );
        let e = err("[plc]\nlisten = \"udp://plc:30100\"\n");
        assert!(e.message.contains("[plc] listen"), "{e}");
        let e = err("[supervision]\n\nmax_restarts = 0\n[fusion]\n");
        assert_eq!(e.line, 3, "{e}");
        assert!(e.message.contains("max_restarts"), "{e}");
        let e = err("");
        assert!(e.message.contains("no node"), "{e}");
        let e = err("[vision]\ntarget = \"no-such-target.toml\"\n");
        assert!(e.message.contains("no-such-target.toml"), "{e}");
        assert_eq!(e.line, 2, "{e}");
        let e = err("domain = \"../x\"\n[fusion]\n");
        assert_eq!(e.line, 1, "{e}");
    }

    #[test]
    fn the_vision_takes_a_target_set() {
        let hall = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/targets/example-hall.toml"
        );
        let p = plan(
            &format!("[vision]\ntarget = \"{hall}\"\n"),
            Path::new("/etc/agvloc/agvloc.toml"),
        )
        .unwrap();
        let vision = p
            .nodes
            .iter()
            .find_map(|(_, n)| match n {
                NodeSpec::Vision(v) => Some(v),
                _ => None,
            })
            .unwrap();
        assert_eq!(vision.targets.len(), 4);
        assert_eq!((vision.targets.id(0), vision.targets.id(3)), (1, 4));
    }

    #[test]
    fn the_fusion_grows_the_vibration_to_the_vision_targets_distance() {
        let hall = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../docs/targets/example-hall.toml"
        );
        let text = format!(
            "[vision]\ntarget = \"{hall}\"\n[fusion]\nvision_vibration_mm = 1.0\n\
             vision_vibration_at_m = 6.0\n[fusion.back]\nrotation_centre_mm = [-2830.0, 0.0]\n\
             vision_vibration_at_m = 5.5\n"
        );
        let p = plan(&text, Path::new("/etc/agvloc/agvloc.toml")).unwrap();
        let (c, placements) = p
            .nodes
            .iter()
            .find_map(|(_, n)| match n {
                NodeSpec::Fusion(c, t) => Some((*c, t.clone())),
                _ => None,
            })
            .unwrap();
        assert_eq!(c.vision_vibration_at_m, 6.0);
        assert_eq!(c.back.unwrap().vision_vibration_at_m, 5.5);
        // The four targets of the example hall, with the facings the file gives (H3 faces −y).
        assert_eq!(placements.len(), 4);
        assert_eq!(placements[2].id, 3);
        assert!((placements[2].normal_rad + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // Without [vision]'s targets it has nothing to measure a sight against: refused.
        let e = plan(
            "[fusion]\nvision_vibration_at_m = 6.0\n",
            Path::new("/x/agvloc.toml"),
        )
        .unwrap_err();
        assert!(e.message.contains("needs [vision]"), "{e}");
        assert_eq!(e.line, 2, "{e}");
        // Without it the vibration is the same at every distance; out of range is refused
        // with its line.
        let p = plan("[fusion]\n", Path::new("/x/agvloc.toml")).unwrap();
        assert!(p.nodes.iter().any(
            |(_, n)| matches!(n, NodeSpec::Fusion(c, t) if c.vision_vibration_at_m == 0.0 && t.is_empty())
        ));
        for bad in ["0.5", "nan", "inf", "-6.0", "31.0"] {
            let e = plan(
                &format!("[fusion]\nvision_vibration_at_m = {bad}\n"),
                Path::new("/x/agvloc.toml"),
            )
            .unwrap_err();
            assert!(e.message.contains("vision_vibration_at_m"), "{bad}: {e}");
            assert_eq!(e.line, 2, "{e}");
        }
    }

    #[test]
    fn the_fusion_takes_a_back_camera_chain() {
        let p = plan(
            "[fusion]\nrotation_centre_mm = [2830.0, 0.0]\n[fusion.back]\n\
             rotation_centre_mm = [-2830.0, 5.0]\nvision_vibration_mm = 0.2\n\
             vision_correlation = [0.5, 0.1]\n",
            Path::new("/x/agvloc.toml"),
        )
        .unwrap();
        let c = p
            .nodes
            .iter()
            .find_map(|(_, n)| match n {
                NodeSpec::Fusion(c, _) => Some(*c),
                _ => None,
            })
            .unwrap();
        let back = c.back.unwrap();
        assert!(
            (back.mounting.rotation_centre_body_m - nalgebra::Vector2::new(-2.83, 0.005)).norm()
                < 1e-12
        );
        assert!((back.vision_extra_cov[(0, 0)] - 0.04e-6).abs() < 1e-15);
        assert_eq!(back.vision_correlation.share, 0.5);
        assert!(c.chain(1).is_some() && c.chain(2).is_none());
        // Without it, none; a bad one is refused with its key.
        let p = plan("[fusion]\n", Path::new("/x/agvloc.toml")).unwrap();
        assert!(p
            .nodes
            .iter()
            .all(|(_, n)| !matches!(n, NodeSpec::Fusion(c, _) if c.back.is_some())));
        let e = plan(
            "[fusion]\n[fusion.back]\nrotation_centre_mm = [-2830.0, 0.0]\nvision_correlation = [3.0, 0.1]\n",
            Path::new("/x/agvloc.toml"),
        )
        .unwrap_err();
        assert!(e.message.contains("back.vision_correlation"), "{e}");
        assert_eq!(e.line, 4, "the key's own line in [fusion.back]: {e}");
        let e = plan("[fusion]\n[fusion.back]\n", Path::new("/x/agvloc.toml")).unwrap_err();
        assert!(e.message.contains("rotation_centre_mm"), "{e}");
        // The relation between the chains: learnt by default, off with [0, 0], else refused
        // unless both σ are above 0 and within reason.
        let relation = |line: &str| {
            plan(
                &format!("[fusion]\n[fusion.back]\nrotation_centre_mm = [-2830.0, 0.0]\n{line}"),
                Path::new("/x/agvloc.toml"),
            )
            .map(|p| {
                p.nodes
                    .iter()
                    .find_map(|(_, n)| match n {
                        NodeSpec::Fusion(c, _) => c.back.map(|b| b.relation),
                        _ => None,
                    })
                    .unwrap()
            })
        };
        assert_eq!(
            relation("").unwrap(),
            agvloc_fusion::relation::RelationModel::default()
        );
        assert!(!relation("relation_sd = [0.0, 0.0]\n").unwrap().enabled());
        let wide = relation("relation_sd = [3.0, 0.05]\n").unwrap();
        assert!((wide.prior_sd_m - 3e-3).abs() < 1e-15 && wide.enabled());
        for bad in [
            "[1.0, 0.0]",
            "[-1.0, 0.01]",
            "[1000.0, 0.01]",
            "[1.0, 90.0]",
            "[nan, 0.01]",
        ] {
            let e = relation(&format!("relation_sd = {bad}\n")).unwrap_err();
            assert!(e.message.contains("back.relation_sd"), "{bad}: {e}");
            assert_eq!(e.line, 4, "{bad}: {e}");
        }
        // Or from the back chain's calibration.toml, beside the file.
        let dir = crate::scratch::scratch_dir("cfg-back");
        std::fs::write(
            dir.join("calibration-back.toml"),
            "yaw_offset_deg = 179.5\nrotation_centre_body_mm = [-2825.0, 3.0]\n",
        )
        .unwrap();
        let config = dir.join("agvloc.toml");
        let p = plan(
            "[fusion]\n[fusion.back]\ncalibration = \"calibration-back.toml\"\n",
            &config,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let back = p
            .nodes
            .iter()
            .find_map(|(_, n)| match n {
                NodeSpec::Fusion(c, _) => c.back,
                _ => None,
            })
            .unwrap();
        assert!(
            (back.mounting.rotation_centre_body_m - nalgebra::Vector2::new(-2.825, 0.003)).norm()
                < 1e-12
        );
        let e = plan(
            "[fusion]\n[fusion.back]\ncalibration = \"calibration-back.toml\"\nrotation_centre_mm = [1.0, 2.0]\n",
            &config,
        )
        .unwrap_err();
        assert!(e.message.contains("not both"), "{e}");
        let e = plan(
            "[fusion]\n[fusion.back]\ncalibration = \"missing.toml\"\n",
            &config,
        )
        .unwrap_err();
        assert!(e.message.contains("back.calibration"), "{e}");
        assert_eq!(e.line, 3, "{e}");
    }

    #[test]
    fn a_back_camera_chain_runs_beside_the_front_one_on_its_own_topics() {
        let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/targets/");
        let front = format!(
            "[platform]\nport = \"/dev/agvloc-platform\"\nhandover = true\n\
             [camera]\ndevice = \"192.168.10.20\"\n\
             [vision]\ntarget = \"{docs}example-hall.toml\"\n\
             [fusion]\nrotation_centre_mm = [2830.0, 0.0]\n"
        );
        let back = format!(
            "[back.platform]\nport = \"/dev/agvloc-platform-back\"\nhandover = true\n\
             [back.camera]\ndevice = \"192.168.10.21\"\n\
             [back.vision]\ntarget = \"{docs}example-hall.toml\"\n"
        );
        let fusion_back = "[fusion.back]\nrotation_centre_mm = [-2830.0, 0.0]\n";
        let p = plan(
            &format!("{front}{back}{fusion_back}"),
            Path::new("/x/agvloc.toml"),
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let names: Vec<_> = p.nodes.iter().map(|n| n.0).collect();
        assert_eq!(
            names,
            [
                "platform",
                "camera",
                "vision",
                "back-platform",
                "back-camera",
                "back-vision",
                "fusion"
            ]
        );
        for (name, spec) in &p.nodes {
            let chain = match spec {
                NodeSpec::Platform(s, track) => {
                    // Each platform aims from its own rotation centre; the back one gives way
                    // to the front camera, the front one to no one.
                    let aim = track.as_ref().and_then(|t| t.aim.clone()).unwrap();
                    let x = aim.rotation_centre_body_m[0];
                    match s.chain {
                        Chain::Front => {
                            assert!((x - 2.83).abs() < 1e-9 && aim.give_way_to.is_none())
                        }
                        Chain::Back => assert!(
                            (x + 2.83).abs() < 1e-9 && aim.give_way_to == Some(Chain::Front)
                        ),
                    }
                    s.chain
                }
                NodeSpec::Camera(c) => c.chain,
                NodeSpec::Vision(v) => v.chain,
                _ => continue,
            };
            assert_eq!(*name, chain.node(name.trim_start_matches("back-")));
            assert_eq!(name.starts_with("back-"), chain == Chain::Back, "{name}");
        }
        // A replay keeps both visions, and waits for both (and the fusion) to start.
        let replay = p.replaying(
            Path::new("/x/r.mcap"),
            1.0,
            "127.0.0.1:1502".parse().unwrap(),
        );
        let names: Vec<_> = replay.nodes.iter().map(|n| n.0).collect();
        assert_eq!(names, ["replay", "vision", "back-vision", "fusion"]);
        let NodeSpec::Replay(r) = &replay.nodes[0].1 else {
            panic!("not a replay: {:?}", replay.nodes[0]);
        };
        assert_eq!(r.consumers, ["vision", "back-vision", "fusion"]);
        // The back vision needs the fusion's back chain; the back platform's errors name its
        // own section.
        let e = err(&format!("{front}{back}"));
        assert!(e.message.contains("[fusion.back]"), "{e}");
        assert_eq!(
            e.line,
            line_of(&format!("{front}{back}"), "back.vision", "")
        );
        let text = format!("{front}{back}{fusion_back}").replace(
            "port = \"/dev/agvloc-platform-back\"\n",
            "port = \"/dev/agvloc-platform-back\"\nlimits_deg = [10.0, 5.0]\n",
        );
        let e = err(&text);
        assert!(e.message.starts_with("[back.platform] limits_deg"), "{e}");
        assert_eq!(e.line, line_of(&text, "back.platform", "limits_deg"));
        // Without a front vision, the back platform gives way to no one.
        let p = plan(
            &format!("[fusion]\n{back}{fusion_back}"),
            Path::new("/x/agvloc.toml"),
        )
        .unwrap();
        assert!(p.nodes.iter().any(|(_, n)| matches!(
            n,
            NodeSpec::Platform(_, Some(crate::nodes::serial::Tracking { aim: Some(a), .. }))
                if a.give_way_to.is_none()
        )));
        // The back chain's head and camera are not the front one's (a folder both may read).
        let e = err(&format!("{front}{back}{fusion_back}").replace("platform-back", "platform"));
        assert!(
            e.message
                .starts_with("[back.platform] port: the front chain's head"),
            "{e}"
        );
        let e = err(&format!("{front}{back}{fusion_back}").replace("10.21", "10.20"));
        assert!(
            e.message
                .starts_with("[back.camera] device: the front chain's camera"),
            "{e}"
        );
        // An unknown key of a back section is refused.
        let e = err("[back.camera]\ndevice = \"x\"\nexposure = 3\n");
        assert!(e.message.contains("exposure"), "{e}");
    }

    #[test]
    fn the_platform_hands_over_between_the_vision_targets_from_the_fusions_pose() {
        let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/targets/");
        let text = |target: &str, platform: &str, fusion: bool| {
            format!(
                "[vision]\ntarget = \"{docs}{target}\"\n[platform]\nport = \"/dev/null\"\n\
                 handover = true\n{platform}{}",
                if fusion {
                    "[fusion]\nrotation_centre_mm = [2830.0, 10.0]\n"
                } else {
                    ""
                }
            )
        };
        let p = plan(
            &text("example-hall.toml", "", true),
            Path::new("/x/agvloc.toml"),
        )
        .unwrap();
        let aim = p
            .nodes
            .iter()
            .find_map(|(_, n)| match n {
                NodeSpec::Platform(_, Some(t)) => t.aim.clone(),
                _ => None,
            })
            .unwrap();
        assert_eq!(aim.targets.len(), 4);
        assert_eq!(aim.targets[3].id, 4);
        assert!((aim.targets[3].normal_rad.abs() - std::f64::consts::PI).abs() < 1e-9);
        assert!((aim.targets[2].centre_m - nalgebra::Vector2::new(12.0, 10.0)).norm() < 0.1);
        assert!((aim.rotation_centre_body_m - nalgebra::Vector2::new(2.83, 0.01)).norm() < 1e-9);
        // What it needs, each refused with the key and why.
        let err = |t: String| plan(&t, Path::new("/x/agvloc.toml")).unwrap_err();
        let e = err(text("T1.toml", "", true));
        assert!(
            e.message.contains("[platform] handover") && e.message.contains("facing_deg"),
            "{e}"
        );
        let e = err(text("example-hall.toml", "", false));
        assert!(e.message.contains("[fusion]"), "{e}");
        let e = err(text("example-hall.toml", "track = false\n", true));
        assert!(e.message.contains("track = true"), "{e}");
        // Without hand-over, no aiming.
        let p = plan(
            &text("example-hall.toml", "", true).replace("handover = true\n", ""),
            Path::new("/x/agvloc.toml"),
        )
        .unwrap();
        assert!(p.nodes.iter().all(|(_, n)| !matches!(
            n,
            NodeSpec::Platform(_, Some(crate::nodes::serial::Tracking { aim: Some(_), .. }))
        )));
    }
}

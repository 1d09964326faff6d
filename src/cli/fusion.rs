//! `agvloc fusion`: the fusion node ([`FusionNode`]) on its own. Its options are the `[fusion]`
//! section of agvloc.toml, checked by the same code.

use super::{live_bus, print_json, stop_requested, Global};
use agvloc_bus::Delivery;
use agvloc_fusion::handover::Placement;
use agvloc_runtime::config::FusionSection;
use agvloc_runtime::drive;
use agvloc_runtime::nodes::fusion::FusionNode;
use anyhow::bail;
use serde_json::json;

/// Options of `agvloc fusion`.
#[derive(Debug, clap::Args)]
pub struct FusionArgs {
    /// Output rate of `fusion/pose`, Hz (at least 10; up to the IMU's rate is useful).
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 10.0)]
    rate_hz: f64,
    /// The camera's rotation centre on the AGV, forward and left of the control centre, mm
    /// (the control-centre calibration).
    #[arg(
        long,
        default_value = "2830,0",
        value_name = "X_MM,Y_MM",
        conflicts_with = "calibration",
        allow_hyphen_values = true
    )]
    rotation_centre_mm: String,
    /// Or: calibration.toml from `agvloc calibrate control-centre`, whose
    /// `rotation_centre_body_mm` is the rotation centre's place.
    #[arg(long)]
    calibration: Option<std::path::PathBuf>,
    /// The mount's vibration, position σ in mm, added to every vision covariance (measure it
    /// with the AGV standing: the spread of vision/pose beyond its own covariance).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0)]
    vision_vibration_mm: f64,
    /// The mount's vibration, yaw σ in degrees, added likewise.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0)]
    vision_vibration_deg: f64,
    /// The distance from the target the vibration was measured at, m (`calibrate vibration`
    /// prints it): a frame of a target in --targets or --placement gets the vibration grown to
    /// its own distance and view angle, as the paper's Eq. 11 grows vision's error (docs/fusion.md).
    /// 0: the same at every distance.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0)]
    vision_vibration_at_m: f64,
    /// The hall's targets (targets.toml, or one target.toml), where the system believes they
    /// stand: what the vibration at distance measures a frame's sight against.
    #[arg(long, value_name = "FILE")]
    targets: Option<std::path::PathBuf>,
    /// Or one target's placement, ID,X_M,Y_M,FACING_RAD (its centre in the world, m, and the
    /// direction it faces, radians: what `agvloc sim --record` prints, exactly), repeated for
    /// each target.
    #[arg(
        long,
        value_name = PLACEMENT_FORM,
        allow_hyphen_values = true,
        conflicts_with = "targets"
    )]
    placement: Vec<String>,
    /// How vision's errors are correlated in time: the SHARE (0..1) of a frame's variance that
    /// follows a Gauss–Markov process with time constant TAU_S (measure both with the AGV
    /// standing, from the autocorrelation of vision/pose; docs/fusion.md). Frames then count
    /// for what they are worth together. Default: independent frames.
    #[arg(long, default_value = "0,0", value_name = "SHARE,TAU_S")]
    vision_correlation: String,
    /// Process noise beyond what the twist's own covariance and the gyro's noise say:
    /// position σ in mm per √s and yaw σ in degrees per √s (docs/fusion.md).
    /// Default: 0.5 mm/√s and 0.1 mrad/√s.
    #[arg(long, value_name = "POS_MM,YAW_DEG")]
    process_noise: Option<String>,
    /// The tyres' scale error range, percent (the odometry's scale is a state with this σ
    /// before vision has seen the AGV move; 0: the speeds are taken at their word).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 3.0)]
    tyre_scale_range_pct: f64,
    /// A back camera (its vision/pose as camera 1): its rotation centre on the AGV, forward and
    /// left of the control centre, mm (negative: behind), from its own control-centre
    /// calibration. Without it, back-camera poses are refused and counted.
    #[arg(long, value_name = "X_MM,Y_MM", allow_hyphen_values = true)]
    back_rotation_centre_mm: Option<String>,
    /// The back camera's mount vibration, position σ in mm (as --vision-vibration-mm).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0, requires = "back_rotation_centre_mm")]
    back_vision_vibration_mm: f64,
    /// The back camera's mount vibration, yaw σ in degrees.
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0, requires = "back_rotation_centre_mm")]
    back_vision_vibration_deg: f64,
    /// Where the back camera's vibration was measured from its target, m (as
    /// --vision-vibration-at-m).
    #[arg(value_parser = super::args::non_negative_f64, long, default_value_t = 0.0, requires = "back_rotation_centre_mm")]
    back_vision_vibration_at_m: f64,
    /// The back camera's correlation in time, SHARE,TAU_S (as --vision-correlation).
    #[arg(long, value_name = "SHARE,TAU_S", requires = "back_rotation_centre_mm")]
    back_vision_correlation: Option<String>,
    /// How far the two chains' calibrations may disagree, σ of position (mm, per axis) and
    /// yaw (degrees): the prior of their relation, which the node estimates online from the
    /// moments both cameras see a target and takes out of both chains' poses (docs/fusion.md).
    /// 0,0 takes the calibrations at their word. Default 1,0.01.
    #[arg(long, value_name = "MM,DEG", requires = "back_rotation_centre_mm")]
    back_relation_sd: Option<String>,
    /// Stop after this many poses.
    #[arg(long)]
    count: Option<u64>,
    /// Hold the fusion while a reader of fusion/pose is full, as a replay holds for its
    /// readers, instead of dropping the reader's oldest poses: for a replay as fast as possible
    /// (`agvloc replay --speed 0`) whose reader must get every pose. The reader must create
    /// fusion/pose without overflow (a lossless publisher), or start after this node; never on
    /// the AGV, where a reader must not hold the fusion.
    #[arg(long)]
    lossless: bool,
    /// At the end, print the counters as one JSON object.
    #[arg(long)]
    json: bool,
}

/// The two numbers of a `flag`'s value written as `form` ("A,B").
fn pair(s: &str, flag: &str, form: &str) -> anyhow::Result<[f64; 2]> {
    super::args::number_pair(s, &[','], flag, form)
}

/// The `[fusion]` section of agvloc.toml these options stand for.
fn section(a: &FusionArgs) -> anyhow::Result<FusionSection> {
    Ok(FusionSection {
        rate_hz: a.rate_hz,
        rotation_centre_mm: match &a.calibration {
            Some(_) => None,
            None => Some(pair(
                &a.rotation_centre_mm,
                "--rotation-centre-mm",
                "X_MM,Y_MM",
            )?),
        },
        calibration: a.calibration.clone(),
        vision_vibration_mm: a.vision_vibration_mm,
        vision_vibration_deg: a.vision_vibration_deg,
        vision_vibration_at_m: a.vision_vibration_at_m,
        vision_correlation: pair(&a.vision_correlation, "--vision-correlation", "SHARE,TAU_S")?,
        process_noise: a
            .process_noise
            .as_deref()
            .map(|p| pair(p, "--process-noise", "POS_MM,YAW_DEG"))
            .transpose()?,
        tyre_scale_range_pct: a.tyre_scale_range_pct,
        back: match &a.back_rotation_centre_mm {
            Some(rc) => Some(agvloc_runtime::config::BackChainSection {
                rotation_centre_mm: Some(pair(rc, "--back-rotation-centre-mm", "X_MM,Y_MM")?),
                calibration: None,
                vision_vibration_mm: a.back_vision_vibration_mm,
                vision_vibration_deg: a.back_vision_vibration_deg,
                vision_vibration_at_m: a.back_vision_vibration_at_m,
                vision_correlation: match &a.back_vision_correlation {
                    Some(c) => pair(c, "--back-vision-correlation", "SHARE,TAU_S")?,
                    None => [0.0, 0.0],
                },
                relation_sd: match &a.back_relation_sd {
                    Some(r) => pair(r, "--back-relation-sd", "MM,DEG")?,
                    None => agvloc_fusion::relation::DEFAULT_PRIOR_SD,
                },
            }),
            None => None,
        },
    })
}

/// How a `--placement` is written.
const PLACEMENT_FORM: &str = "ID,X_M,Y_M,FACING_RAD";

/// A `--placement ID,X_M,Y_M,FACING_RAD`.
fn placement(s: &str) -> anyhow::Result<Placement> {
    let p: Vec<&str> = s.split(',').map(str::trim).collect();
    let [id, x, y, facing] = p[..] else {
        bail!("--placement wants {PLACEMENT_FORM}, not `{s}`");
    };
    let id: u16 = match id.parse() {
        Ok(0) | Err(_) => bail!("--placement `{s}`: the id is a target's, 1 ..= 65535"),
        Ok(id) => id,
    };
    // A hall is within a kilometre; a facing within a turn either way.
    let num = |v: &str, what: &str, max: f64| {
        v.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && v.abs() <= max)
            .ok_or_else(|| anyhow::anyhow!("--placement `{s}`: {what} is a number within ±{max}"))
    };
    Ok(Placement {
        id,
        centre_m: nalgebra::Vector2::new(num(x, "X_M", 1000.0)?, num(y, "Y_M", 1000.0)?),
        normal_rad: num(facing, "FACING_RAD (radians)", std::f64::consts::TAU)?,
    })
}

/// The targets' placements of `--targets` or `--placement` (each id once).
fn placements(a: &FusionArgs) -> anyhow::Result<Vec<Placement>> {
    let p: Vec<Placement> = match &a.targets {
        Some(f) => agvloc_fusion::files::load_targets(f)
            .map_err(|e| anyhow::anyhow!("--targets: {e}"))?
            .sights(),
        None => a
            .placement
            .iter()
            .map(|p| placement(p))
            .collect::<anyhow::Result<_>>()?,
    };
    if let Some(t) = p
        .iter()
        .find(|t| p.iter().filter(|u| u.id == t.id).count() > 1)
    {
        bail!("--placement: target {} is placed twice", t.id);
    }
    let grows = a.vision_vibration_at_m > 0.0 || a.back_vision_vibration_at_m > 0.0;
    if grows && p.is_empty() {
        bail!(
            "--vision-vibration-at-m needs the targets to measure each frame's distance \
             against: --targets FILE or --placement {}",
            PLACEMENT_FORM
        );
    }
    Ok(p)
}

/// Runs the fusion node.
pub fn fusion(global: &Global, a: FusionArgs) -> anyhow::Result<()> {
    let config = section(&a)?
        .node_config(std::path::Path::new("."))
        .map_err(|e| anyhow::anyhow!("--{}: {}", e.key.replace(['_', '.'], "-"), e.message))?;
    let placements = placements(&a)?;
    let bus = live_bus(global, "fusion")?;
    let delivery = if a.lossless {
        Delivery::Lossless
    } else {
        Delivery::Live
    };
    let mut node = FusionNode::new(&bus, config, a.count, delivery)?.with_placements(placements);
    if a.lossless && node.output_overflows() {
        eprintln!(
            "warning: fusion/pose already existed with overflow (a reader started first): a \
             slow reader of it still loses poses; create it without overflow first"
        );
    }
    drive(&mut node, &bus, &stop_requested)?;
    if a.json {
        let s = node.core().stats();
        let e = node.core().estimator().stats();
        let n = node.fusion_counters();
        print_json(&json!({
            "messages": s.messages,
            "poses": n.poses,
            "errors": s.errors,
            "invalid_twists": n.invalid_twists,
            "invalid_imu": n.invalid_imu,
            "invalid_vision": n.invalid_vision,
            "unknown_camera": s.unknown_camera,
            "vision_by_camera": s.vision_by_camera,
            "vision_used_by_camera": s.vision_used_by_camera,
            "resets": n.resets,
            "set_poses": n.set_poses,
            "vision_rejected": e.rejected,
            "late": e.late,
            "duplicates": e.duplicates,
            "too_old": e.too_old,
            "chain_relation": super::chain_relation_json(node.core().chain_relation()),
        }))?;
    }
    Ok(())
}

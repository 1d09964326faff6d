//! `agvloc vision`: the vision node ([`VisionNode`]) on its own. `camera/frame` and
//! `platform/state` in; `vision/blobs` and `vision/pose` out, stamped with each frame's
//! exposure. Its options are the `[vision]` section of agvloc.toml, checked by the same code.

use super::{live_bus, print_json, stop_requested, Global};
use agvloc_runtime::config::VisionSection;
use agvloc_runtime::drive;
use agvloc_runtime::nodes::vision::VisionNode;
use serde_json::json;
use std::path::PathBuf;

/// Options of `agvloc vision`.
#[derive(Debug, clap::Args)]
pub struct VisionNodeArgs {
    #[command(flatten)]
    setup: super::vision::Setup,
    /// calibration.toml (`agvloc calibrate`): the rotation centre in the camera, the yaw offset
    /// and the vision correction (default: neutral).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// The platform's angle step, degrees (its quantisation enters the yaw's variance).
    #[arg(value_parser = super::args::positive_f64, long, default_value_t = 0.01)]
    platform_step_deg: f64,
    /// The camera chain it serves: front (camera/frame, platform/state, camera 0) or back
    /// (back/camera/frame, back/platform/state, camera 1).
    #[arg(long, value_enum, default_value_t = super::args::ChainArg::Front)]
    chain: super::args::ChainArg,
    /// Stop after this many frames.
    #[arg(long)]
    count: Option<u64>,
    /// At the end, print the counters as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs the vision node.
pub fn vision_node(global: &Global, a: VisionNodeArgs) -> anyhow::Result<()> {
    let section = VisionSection {
        camera: a.setup.camera.clone(),
        target: a.setup.target.clone(),
        calibration: a.calibration.clone(),
        platform_step_deg: a.platform_step_deg,
    };
    let setup = section
        .setup(std::path::Path::new("."))
        .map_err(|e| anyhow::anyhow!("--{}: {}", e.key.replace('_', "-"), e.message))?;
    let chain: agvloc_bus::topic::Chain = a.chain.into();
    let bus = live_bus(global, chain.node("vision"))?;
    let mut node = VisionNode::new(&bus, setup.core(), a.count, chain)?;
    drive(&mut node, &bus, &stop_requested)?;
    let n = node.vision_counters();
    if a.json {
        print_json(&json!({
            "frames": n.frames,
            "poses": n.poses,
            "tracked": n.tracked,
            "no_pose": n.no_pose,
            "no_platform_angle": n.no_platform_angle,
            "platform_turning": n.platform_turning,
            "bad_frames": n.bad_frames,
        }))?;
    }
    Ok(())
}

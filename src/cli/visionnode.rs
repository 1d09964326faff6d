//! `agvloc vision`: the vision node. `camera/frame` and `platform/state` in; `vision/blobs` and
//! `vision/pose` out, stamped with each frame's exposure. The logic is
//! [`agvloc_fusion::vision_node::VisionCore`]; this is its adapter to the bus.

use super::{live_bus, print_json, stop_requested, Global, HealthReporter};
use agvloc_bus::payload::{
    Blob as WireBlob, FrameHeader, VisionBlobs, VisionPose, MAX_BLOBS, PIXEL_FORMAT_MONO16,
    PIXEL_FORMAT_MONO8,
};
use agvloc_bus::topic::{PlatformStateTopic, VisionBlobsTopic, VisionPoseTopic};
use agvloc_fusion::blobs::Image;
use agvloc_fusion::files;
use agvloc_fusion::vision::{Calibration, VisionConfig};
use agvloc_fusion::vision_node::{FrameError, FrameOutput, VisionCore};
use anyhow::bail;
use serde_json::json;
use std::path::PathBuf;
use std::time::Duration;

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
    /// Stop after this many frames.
    #[arg(long)]
    count: Option<u64>,
    /// At the end, print the counters as one JSON object.
    #[arg(long)]
    json: bool,
}

/// Counters of the node.
#[derive(Debug, Default)]
struct Counters {
    frames: u64,
    poses: u64,
    tracked: u64,
    no_pose: u64,
    no_platform: u64,
    bad_frames: u64,
}

/// The `vision/pose` payload of a fix.
pub fn pose_payload(o: &FrameOutput, frame_seq: u32) -> Option<VisionPose> {
    let f = o.fix.as_ref().ok()?;
    let leds = u32::try_from(f.leds_used).unwrap_or(u32::MAX);
    Some(VisionPose {
        reprojection_rms_px: f.rms_px,
        ..super::fusion::vision_payload(&f.pose, &f.cov, leds, frame_seq)
    })
}

/// The `vision/blobs` payload of a frame: the brightest first, as many as fit.
pub fn blobs_payload(o: &FrameOutput) -> VisionBlobs {
    let mut blobs = o.blobs.clone();
    blobs.sort_by_key(|b| std::cmp::Reverse(b.peak));
    let mut p = VisionBlobs {
        count: u32::try_from(blobs.len().min(MAX_BLOBS)).unwrap_or(0),
        dropped: u32::try_from(blobs.len().saturating_sub(MAX_BLOBS)).unwrap_or(u32::MAX),
        blobs: [WireBlob::default(); MAX_BLOBS],
    };
    for (w, b) in p.blobs.iter_mut().zip(&blobs) {
        *w = WireBlob {
            u_px: b.centre[0] as f32,
            v_px: b.centre[1] as f32,
            pixels: u32::try_from(b.pixels).unwrap_or(u32::MAX),
            peak: b.peak,
        };
    }
    p
}

/// Feeds one frame to `core`: Mono8 as it is, Mono16 little-endian; a frame of another size
/// or format than the camera's is refused with the reason.
pub fn feed_frame(
    core: &mut VisionCore,
    header: &FrameHeader,
    pixels: &[u8],
) -> Result<Vec<FrameOutput>, String> {
    let c = core.camera();
    let fits =
        |off: u32, len: u32, sensor: u32| u64::from(off) + u64::from(len) <= u64::from(sensor);
    if !(fits(header.offset_x_px, header.width, c.width)
        && fits(header.offset_y_px, header.height, c.height))
    {
        return Err(format!(
            "frame is {}×{} at ({}, {}), beyond the camera's {}×{} sensor",
            header.width, header.height, header.offset_x_px, header.offset_y_px, c.width, c.height
        ));
    }
    let (w, h) = (header.width as usize, header.height as usize);
    let offset = [header.offset_x_px as usize, header.offset_y_px as usize];
    let t = header.msg.t_event_ns;
    match header.pixel_format {
        PIXEL_FORMAT_MONO8 => {
            let img = Image::new(w, h, pixels).map_err(|e| e.to_string())?;
            Ok(core.frame_in_window(t, &img, offset))
        }
        PIXEL_FORMAT_MONO16 => {
            let px: Vec<u16> = pixels
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            let img = Image::new(w, h, &px).map_err(|e| e.to_string())?;
            Ok(core.frame_in_window(t, &img, offset))
        }
        f => Err(format!(
            "pixel format 0x{f:08x} is neither Mono8 nor Mono16"
        )),
    }
}

/// The node's publishers and counters.
struct Outputs {
    poses: agvloc_bus::Publisher<agvloc_bus::ipc::Service, VisionPoseTopic>,
    blobs: agvloc_bus::Publisher<agvloc_bus::ipc::Service, VisionBlobsTopic>,
    /// (exposure, frame sequence number) of the frames not yet put out.
    seqs: std::collections::VecDeque<(u64, u32)>,
    n: Counters,
}

impl Outputs {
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
                Err(FrameError::NoPlatformAngle) => self.n.no_platform += 1,
                Err(FrameError::Vision(e)) => {
                    self.n.no_pose += 1;
                    tracing::debug!("vision: frame at {} ns: {e}", o.t_ns);
                }
            }
            if let Some(p) = pose_payload(&o, seq) {
                self.poses.publish(o.t_ns, &p)?;
            }
        }
        Ok(())
    }
}

/// Runs the vision node.
pub fn vision_node(global: &Global, a: VisionNodeArgs) -> anyhow::Result<()> {
    let (camera, target) = a.setup.load()?;
    let calibration = match &a.calibration {
        Some(p) => files::load_calibration(p)?.vision,
        None => Calibration::default(),
    };
    if !(a.platform_step_deg.is_finite() && (0.0..=10.0).contains(&a.platform_step_deg)) {
        bail!(
            "--platform-step-deg must be between 0 and 10, not {}",
            a.platform_step_deg
        );
    }
    let mut core = VisionCore::new(
        camera,
        target,
        calibration,
        VisionConfig::default(),
        a.platform_step_deg.to_radians(),
    );
    let bus = live_bus(global, "vision")?;
    let frames = bus.frame_subscriber()?;
    let platform = bus.subscriber::<PlatformStateTopic>()?;
    let mut out = Outputs {
        poses: bus.publisher::<VisionPoseTopic>()?,
        blobs: bus.publisher::<VisionBlobsTopic>()?,
        seqs: Default::default(),
        n: Counters::default(),
    };
    let mut health = HealthReporter::new(&bus, "vision")?;
    let done = |n: &Counters| {
        a.count
            .is_some_and(|c| n.poses + n.no_pose + n.no_platform >= c)
    };
    while !stop_requested() && !done(&out.n) {
        let mut got = false;
        // Every platform reading published before a frame is taken before that frame: the
        // queue is drained again after each frame arrives (a reading published before the
        // frame is in its queue by then), so a replay gives the same poses at any speed.
        let readings = |core: &mut VisionCore, out: &mut Outputs| -> anyhow::Result<bool> {
            let mut any = false;
            while let Some(m) = platform.receive()? {
                any = true;
                let angle = m.payload.angle_deg.to_radians();
                out.publish(core.platform(m.header.t_event_ns, angle))?;
            }
            Ok(any)
        };
        got |= readings(&mut core, &mut out)?;
        while let Some(s) = frames.receive()? {
            got = true;
            readings(&mut core, &mut out)?;
            out.n.frames += 1;
            let h = *s.header();
            out.seqs.push_back((h.msg.t_event_ns, h.msg.seq as u32));
            match feed_frame(&mut core, &h, s.pixels()) {
                Ok(outs) => out.publish(outs)?,
                Err(e) => {
                    out.seqs.pop_back();
                    out.n.bad_frames += 1;
                    tracing::warn!("vision: frame {} refused: {e}", h.msg.seq);
                }
            }
        }
        let n = &out.n;
        health.tick(
            bus.clock().now_ns(),
            true,
            n.frames,
            n.poses,
            n.bad_frames + n.no_platform,
        )?;
        if !got {
            out.poses.update_connections()?;
            bus.wait(Duration::from_millis(1));
        }
    }
    out.publish(core.finish())?;
    let n = &out.n;
    if a.json {
        print_json(&json!({
            "frames": n.frames,
            "poses": n.poses,
            "tracked": n.tracked,
            "no_pose": n.no_pose,
            "no_platform_angle": n.no_platform,
            "bad_frames": n.bad_frames,
        }))?;
    }
    Ok(())
}

//! Payload ↔ domain conversions, one place each: bus payloads into the fusion node's
//! messages, estimates and vision fixes into payloads, frames into the vision core.

use agvloc_bus::payload::{
    Blob as WireBlob, FrameHeader, FusionPose, OdometryTwist, VisionBlobs, VisionPose, MAX_BLOBS,
    PIXEL_FORMAT_MONO16, PIXEL_FORMAT_MONO8, STATE_DEAD_RECKONING, STATE_INITIALISING, STATE_LOST,
    STATE_TRACKING,
};
use agvloc_fusion::blobs::Image;
use agvloc_fusion::estimator::{Estimate, Validity};
use agvloc_fusion::handover::Placement;
use agvloc_fusion::kinematics::Twist;
use agvloc_fusion::node::{Message, Sight};
use agvloc_fusion::vision_node::{FrameOutput, VisionCore};
use agvloc_plc::{TWIST_INVALID, TWIST_SLIP};
use nalgebra::{Matrix3, Vector3};

/// A row-major 3×3 of a payload as a matrix.
pub fn matrix(c: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(c)
}

/// A matrix as a payload's row-major 3×3.
pub fn row_major(m: &Matrix3<f64>) -> [f64; 9] {
    std::array::from_fn(|i| m[(i / 3, i % 3)])
}

/// The fusion message of an `odometry/twist`: `None` for a twist flagged invalid or holding a
/// NaN/∞ (from a publisher that did not check).
pub fn twist_message(t_ns: u64, p: &OdometryTwist) -> Option<Message> {
    use agvloc_bus::wire::WireField;
    (p.flags & TWIST_INVALID == 0 && p.is_finite()).then_some(Message::Twist {
        t_ns,
        twist: Twist {
            vx_mps: p.vx_mps,
            vy_mps: p.vy_mps,
            omega_radps: p.omega_radps,
        },
        cov: matrix(&p.covariance),
        slip: p.flags & TWIST_SLIP != 0,
    })
}

/// The fusion message of a `vision/pose`, with where it was seen from if its target is one of
/// `placements` (where the system believes the hall's targets stand).
pub fn vision_message(t_ns: u64, p: &VisionPose, placements: &[Placement]) -> Message {
    let sight = placements
        .iter()
        .find(|t| u32::from(t.id) == p.target_id)
        .map(|t| Sight::of(t, &nalgebra::Vector2::new(p.x_m, p.y_m)));
    Message::Vision {
        t_ns,
        // A camera id beyond the node's cameras is refused there, and counted.
        camera: u8::try_from(p.camera_id).unwrap_or(u8::MAX),
        pose: Vector3::new(p.x_m, p.y_m, p.yaw_rad),
        cov: matrix(&p.covariance),
        sight,
    }
}

/// The `vision/pose` payload of a rotation-centre pose from the LEDs of target `target_id`,
/// seen by camera `camera_id` (0 the front or only one, 1 the back one).
pub fn vision_payload(
    pose: &Vector3<f64>,
    cov: &Matrix3<f64>,
    leds: u32,
    frame: u32,
    target_id: u32,
    camera_id: u32,
) -> VisionPose {
    VisionPose {
        x_m: pose[0],
        y_m: pose[1],
        yaw_rad: pose[2],
        covariance: row_major(cov),
        reprojection_rms_px: 0.0,
        leds_used: leds,
        frame_seq: frame,
        target_id,
        camera_id,
    }
}

/// The `fusion/pose` payload of an estimate.
pub fn pose_payload(e: &Estimate, leds_used: u32) -> FusionPose {
    FusionPose {
        x_m: e.pose[0],
        y_m: e.pose[1],
        yaw_rad: e.pose[2],
        covariance: row_major(&e.cov),
        vx_mps: e.twist.vx_mps,
        vy_mps: e.twist.vy_mps,
        omega_radps: e.twist.omega_radps,
        age_of_last_fix_ns: e.age_of_last_fix_ns.unwrap_or(u64::MAX),
        state: match e.validity {
            Validity::Initialising => STATE_INITIALISING,
            Validity::Tracking => STATE_TRACKING,
            Validity::DeadReckoning => STATE_DEAD_RECKONING,
            Validity::Lost => STATE_LOST,
        },
        leds_used,
    }
}

/// The `vision/pose` payload of a frame's fix (none without one).
pub fn fix_payload(o: &FrameOutput, frame_seq: u32) -> Option<VisionPose> {
    let f = o.fix.as_ref().ok()?;
    let leds = u32::try_from(f.leds_used).unwrap_or(u32::MAX);
    Some(VisionPose {
        reprojection_rms_px: f.rms_px,
        // The vision node is the front (or only) camera's.
        ..vision_payload(&f.pose, &f.cov, leds, frame_seq, f.target_id, 0)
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

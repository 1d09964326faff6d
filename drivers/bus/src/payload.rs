//! The payloads of every bus topic (docs/design.md §2): fixed-size `#[repr(C)]` structs that travel through
//! shared memory unchanged, with stable type names and units in every field name.
//!
//! Enumerations are carried as integers (`state: u32`), never as Rust enums: a payload is read
//! from memory another process wrote, and every bit pattern must be a valid value.
// The ZeroCopySend derive emits `unsafe impl`s; the compiler checks its requirement (every field
// is itself ZeroCopySend and the type is #[repr(C)]), so no other unsafe code lives here.
#![allow(unsafe_code)]

use crate::wire_struct;
use iceoryx2::prelude::ZeroCopySend;

wire_struct! {
    /// The user header of every fixed-size topic: sequence number and times on the host clock.
    pub struct MsgHeader as "agvloc.MsgHeader" {
        /// Publisher's sequence number, +1 per message from 0.
        pub seq: u64,
        /// Time of the physical event the message describes (exposure mid-point, sample
        /// time), host monotonic nanoseconds.
        pub t_event_ns: u64,
        /// Time the message was published, host monotonic nanoseconds.
        pub t_publish_ns: u64,
    }
}

/// GenICam PFNC code of 8-bit monochrome pixels.
pub const PIXEL_FORMAT_MONO8: u32 = 0x0108_0001;
/// GenICam PFNC code of 16-bit monochrome pixels (little-endian).
pub const PIXEL_FORMAT_MONO16: u32 = 0x0110_0007;

wire_struct! {
    /// The user header of `camera/frame`; the pixels follow as a `[u8]` slice, rows packed.
    pub struct FrameHeader as "agvloc.FrameHeader" {
        /// Sequence number and times; `t_event_ns` is the exposure mid-point.
        pub msg: MsgHeader,
        /// Image width, pixels.
        pub width: u32,
        /// Image height, pixels.
        pub height: u32,
        /// GenICam PFNC pixel format ([`PIXEL_FORMAT_MONO8`], [`PIXEL_FORMAT_MONO16`]).
        pub pixel_format: u32,
        /// Exposure time, microseconds.
        pub exposure_us: f32,
        /// Analogue gain, dB.
        pub gain_db: f32,
        /// Camera's own frame counter (0 when the camera has none).
        pub camera_frame_id: u32,
        /// Column of the sensor where the frame's first column was read (a sensor window,
        /// ROI readout; 0 for a full frame), pixels.
        pub offset_x_px: u32,
        /// Row of the sensor where the frame's first row was read, pixels.
        pub offset_y_px: u32,
    }
}

impl FrameHeader {
    /// Bytes per pixel of the header's pixel format, or `None` for a format agvloc does not read.
    pub fn bytes_per_pixel(&self) -> Option<usize> {
        match self.pixel_format {
            PIXEL_FORMAT_MONO8 => Some(1),
            PIXEL_FORMAT_MONO16 => Some(2),
            _ => None,
        }
    }

    /// The byte length of the pixels this header describes, if its format is known.
    pub fn frame_bytes(&self) -> Option<usize> {
        let bpp = self.bytes_per_pixel()?;
        (self.width as usize)
            .checked_mul(self.height as usize)?
            .checked_mul(bpp)
    }
}

/// Direction of raw device traffic: bytes received from the device.
pub const DIRECTION_RX: u32 = 0;
/// Direction of raw device traffic: bytes sent to the device.
pub const DIRECTION_TX: u32 = 1;

wire_struct! {
    /// The user header of the `raw/*` topics: one chunk of bytes as it crossed a device link
    /// (a serial read, a datagram, a TCP segment), which follows as a `[u8]` slice.
    pub struct RawHeader as "agvloc.RawHeader" {
        /// Sequence number and times; `t_event_ns` is when the bytes were read or written.
        pub msg: MsgHeader,
        /// [`DIRECTION_RX`] or [`DIRECTION_TX`].
        pub direction: u32,
        /// Link-specific tag (0 unless the driver documents one, e.g. a TCP connection number).
        pub link: u32,
    }
}

wire_struct! {
    /// `platform/state`: the rotating platform's pan angle.
    pub struct PlatformState as "agvloc.PlatformState" {
        /// Measured pan angle, degrees, in [0, 360).
        pub angle_deg: f64,
        /// Commanded pan angle, degrees: where the head was last sent, or its own angle while
        /// it follows by speed or has not been sent anywhere. Vision refuses the frames next to
        /// a reading of a moving head more than 2° from it (docs/vision.md), so a producer must
        /// not leave it at 0 for a head that is not going there.
        pub target_angle_deg: f64,
        /// 1 while the platform is moving, else 0.
        pub moving: u32,
        /// Fault bits: 0 no reply, 1 checksum errors, 2 soft limit reached, 3 alarm from head.
        pub faults: u32,
    }
}

wire_struct! {
    /// `imu/sample`: one IMU measurement.
    pub struct ImuSample as "agvloc.ImuSample" {
        /// Rate of turn about the vertical axis, rad/s, counter-clockwise positive.
        pub yaw_rate_radps: f64,
        /// Yaw from the IMU's own filter, rad.
        pub yaw_rad: f64,
        /// Roll, rad.
        pub roll_rad: f64,
        /// Pitch, rad.
        pub pitch_rad: f64,
        /// The IMU's packet counter.
        pub counter: u32,
        /// The IMU's status word.
        pub status: u32,
    }
}

wire_struct! {
    /// `plc/wheels`: the four wheels as the PLC reported them (order FL, FR, RL, RR).
    pub struct PlcWheels as "agvloc.PlcWheels" {
        /// Steering angle of each wheel, degrees, counter-clockwise seen from above.
        pub steer_deg: [f32; 4],
        /// Speed of each wheel along its heading, m/s.
        pub speed_mps: [f32; 4],
        /// The telegram's sequence number.
        pub plc_seq: u32,
        /// The PLC's millisecond timer.
        pub plc_time_ms: u32,
        /// Drive mode (docs/protocols.md §3).
        pub mode: u16,
        /// Status bits (docs/protocols.md §3).
        pub status: u16,
    }
}

wire_struct! {
    /// `odometry/twist`: the body twist at the control centre from four-wheel-steering
    /// kinematics.
    pub struct OdometryTwist as "agvloc.OdometryTwist" {
        /// Forward velocity, m/s.
        pub vx_mps: f64,
        /// Sideways velocity (left positive), m/s.
        pub vy_mps: f64,
        /// Yaw rate, rad/s, counter-clockwise positive.
        pub omega_radps: f64,
        /// Covariance of (vx, vy, ω), row-major 3×3, SI units squared.
        pub covariance: [f64; 9],
        /// RMS residual of the least-squares kinematics, m/s.
        pub residual_rms_mps: f64,
        /// Bits: 0 slip suspected, 1 odometry invalid.
        pub flags: u32,
        /// Reserved, 0.
        pub reserved: u32,
    }
}

/// Capacity of [`VisionBlobs`].
pub const MAX_BLOBS: usize = 32;

wire_struct! {
    /// One detected blob.
    pub struct Blob as "agvloc.Blob" {
        /// Column of the intensity-weighted centre, pixels.
        pub u_px: f32,
        /// Row of the intensity-weighted centre, pixels.
        pub v_px: f32,
        /// Pixels above the threshold.
        pub pixels: u32,
        /// Brightest pixel value.
        pub peak: u32,
    }
}

wire_struct! {
    /// `vision/blobs`: the blobs of one frame (stamped with its exposure time).
    pub struct VisionBlobs as "agvloc.VisionBlobs" {
        /// Valid entries at the start of `blobs`.
        pub count: u32,
        /// Blobs found beyond the capacity and not carried.
        pub dropped: u32,
        /// The blobs, brightest first.
        pub blobs: [Blob; MAX_BLOBS],
    }
}

wire_struct! {
    /// `vision/pose`: the rotation-centre pose in the world from one frame, stamped at exposure.
    /// Version 2 (`agvloc.VisionPose.v2`) added `target_id` and `camera_id`; recordings of
    /// version 1 (`agvloc.VisionPose`) are read as version 2 with both 0 ([`vision_pose_v1`]).
    pub struct VisionPose as "agvloc.VisionPose.v2" {
        /// Position x, metres, world frame.
        pub x_m: f64,
        /// Position y, metres.
        pub y_m: f64,
        /// Yaw, radians, counter-clockwise from +x.
        pub yaw_rad: f64,
        /// Covariance of (x, y, yaw), row-major 3×3, SI units squared.
        pub covariance: [f64; 9],
        /// Reprojection RMS of the LEDs used, pixels.
        pub reprojection_rms_px: f64,
        /// LEDs used in the pose.
        pub leds_used: u32,
        /// Sequence number of the frame the pose came from.
        pub frame_seq: u32,
        /// The id of the target the LEDs are of (`targets.toml`; 1 for a single
        /// `target.toml`); 0: not known (a version-1 recording).
        pub target_id: u32,
        /// The camera chain the frame came from: 0 the front (or only) camera, 1 the back.
        pub camera_id: u32,
    }
}

/// `vision/pose` before the target and camera ids: its type name, and its payload's length in
/// bytes (after the [`MsgHeader`]).
pub mod vision_pose_v1 {
    /// The type name of version 1.
    pub const TYPE_NAME: &str = "agvloc.VisionPose";
    /// Its payload's bytes: 3 + 9 + 1 doubles and 2 u32.
    pub const PAYLOAD_BYTES: usize = 13 * 8 + 2 * 4;

    /// A recorded version-1 message (header and payload) as version 2: `target_id` and
    /// `camera_id` 0 appended. `None` if it is not one's length.
    pub fn upgrade(bytes: &[u8]) -> Option<Vec<u8>> {
        use crate::wire::Wire;
        let header = super::MsgHeader::default().to_wire().len();
        (bytes.len() == header + PAYLOAD_BYTES).then(|| {
            let mut v = bytes.to_vec();
            v.extend_from_slice(&[0u8; 8]);
            v
        })
    }
}

/// `fusion/pose` state: no estimate yet.
pub const STATE_INITIALISING: u32 = 0;
/// `fusion/pose` state: vision fixes arrive and are used.
pub const STATE_TRACKING: u32 = 1;
/// `fusion/pose` state: no recent vision; predicted from odometry and IMU.
pub const STATE_DEAD_RECKONING: u32 = 2;
/// `fusion/pose` state: the estimate is not to be trusted; never a valid pose.
pub const STATE_LOST: u32 = 3;
/// `fusion/pose` state: a fault stops estimation.
pub const STATE_FAULT: u32 = 4;

/// The name of a `fusion/pose` state value, as written in logs and JSON.
pub fn state_name(state: u32) -> &'static str {
    match state {
        STATE_INITIALISING => "initialising",
        STATE_TRACKING => "tracking",
        STATE_DEAD_RECKONING => "dead_reckoning",
        STATE_LOST => "lost",
        STATE_FAULT => "fault",
        _ => "unknown",
    }
}

wire_struct! {
    /// `fusion/pose`: the AGV control-centre pose in the world.
    pub struct FusionPose as "agvloc.FusionPose" {
        /// Position x, metres, world frame.
        pub x_m: f64,
        /// Position y, metres.
        pub y_m: f64,
        /// Yaw, radians, counter-clockwise from +x, in (−π, π].
        pub yaw_rad: f64,
        /// Covariance of (x, y, yaw), row-major 3×3, SI units squared.
        pub covariance: [f64; 9],
        /// Body velocity forward, m/s.
        pub vx_mps: f64,
        /// Body velocity sideways, m/s.
        pub vy_mps: f64,
        /// Yaw rate, rad/s.
        pub omega_radps: f64,
        /// Age of the last vision fix at `t_event_ns`, nanoseconds (`u64::MAX`: none yet).
        pub age_of_last_fix_ns: u64,
        /// Validity state: `STATE_*`.
        pub state: u32,
        /// LEDs used in the last vision fix.
        pub leds_used: u32,
    }
}

impl FusionPose {
    /// Whether this pose may be used for control: only in `tracking` and `dead_reckoning`.
    pub fn is_valid(&self) -> bool {
        matches!(self.state, STATE_TRACKING | STATE_DEAD_RECKONING)
    }
}

/// `gateway/command`: set the pose to (x, y, yaw).
pub const COMMAND_SET_POSE: u32 = 1;
/// `gateway/command`: reset the filter (it starts again from the next vision fix).
pub const COMMAND_RESET_FILTER: u32 = 2;
/// `gateway/command`: sweep the platform to search for the target.
pub const COMMAND_START_SEARCH: u32 = 3;

wire_struct! {
    /// `gateway/command`: a command the PLC wrote into the command block (registers 100–108),
    /// forwarded by the gateway once per new sequence value.
    pub struct GatewayCommand as "agvloc.GatewayCommand" {
        /// `COMMAND_*`.
        pub command: u32,
        /// The sequence value of register 107 that executed it.
        pub sequence: u32,
        /// For `COMMAND_SET_POSE`: x, metres, world frame.
        pub x_m: f64,
        /// For `COMMAND_SET_POSE`: y, metres.
        pub y_m: f64,
        /// For `COMMAND_SET_POSE`: yaw, radians.
        pub yaw_rad: f64,
    }
}

/// Capacity of a node name in [`Health`].
pub const NODE_NAME_BYTES: usize = 32;

/// `health` status: working.
pub const HEALTH_OK: u32 = 0;
/// `health` status: working with errors.
pub const HEALTH_DEGRADED: u32 = 1;
/// `health` status: not working.
pub const HEALTH_FAULT: u32 = 2;

wire_struct! {
    /// `health`: one node's status and counters, once a second.
    pub struct Health as "agvloc.Health" {
        /// The node's name, UTF-8, zero-padded.
        pub node: [u8; NODE_NAME_BYTES],
        /// `HEALTH_*`.
        pub status: u32,
        /// Code of the last error (0 none); the list is in `docs/`.
        pub last_error_code: u32,
        /// Messages taken in since start.
        pub messages_in: u64,
        /// Messages published since start.
        pub messages_out: u64,
        /// Errors counted since start.
        pub errors: u64,
    }
}

/// `node` as a zero-padded name field (cut to [`NODE_NAME_BYTES`] at a character boundary).
pub fn name_field(node: &str) -> [u8; NODE_NAME_BYTES] {
    let mut field = [0u8; NODE_NAME_BYTES];
    let end = floor_char_boundary(node, NODE_NAME_BYTES);
    field[..end].copy_from_slice(&node.as_bytes()[..end]);
    field
}

/// The name in a zero-padded name field (invalid UTF-8 is replaced).
pub fn field_name(field: &[u8; NODE_NAME_BYTES]) -> String {
    let end = field
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(NODE_NAME_BYTES);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

/// The largest index ≤ `max` that is a character boundary of `s`.
pub fn floor_char_boundary(s: &str, max: usize) -> usize {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    end
}

impl Health {
    /// A record for `node` (cut to [`NODE_NAME_BYTES`] at a character boundary).
    pub fn named(node: &str) -> Self {
        Self {
            node: name_field(node),
            ..Self::default()
        }
    }

    /// The node's name (invalid UTF-8 is replaced).
    pub fn node_name(&self) -> String {
        field_name(&self.node)
    }
}

/// `log` level: debug (and trace). The numbers are Foxglove's `LogLevel`s.
pub const LOG_DEBUG: u32 = 1;
/// `log` level: info.
pub const LOG_INFO: u32 = 2;
/// `log` level: warning.
pub const LOG_WARN: u32 = 3;
/// `log` level: error.
pub const LOG_ERROR: u32 = 4;
/// Capacity of one `log` line's text, bytes (a longer line is cut at a character boundary).
pub const LOG_TEXT_BYTES: usize = 1024;

/// The name of a `LOG_*` level (`debug`, `info`, `warn`, `error`), or `None`.
pub fn log_level_name(level: u32) -> Option<&'static str> {
    match level {
        LOG_DEBUG => Some("debug"),
        LOG_INFO => Some("info"),
        LOG_WARN => Some("warn"),
        LOG_ERROR => Some("error"),
        _ => None,
    }
}

wire_struct! {
    /// The user header of `log`: one line a node logged; its text follows as a UTF-8 `[u8]`
    /// slice of at most [`LOG_TEXT_BYTES`].
    pub struct LogHeader as "agvloc.LogHeader" {
        /// Sequence number and times; `t_event_ns` is when the line was logged.
        pub msg: MsgHeader,
        /// `LOG_*`.
        pub level: u32,
        /// Lines of this process lost before this one (queue full, bus refused), saturating.
        pub dropped_before: u32,
        /// The node that logged it, UTF-8, zero-padded.
        pub node: [u8; NODE_NAME_BYTES],
    }
}

impl LogHeader {
    /// The node's name (invalid UTF-8 is replaced).
    pub fn node_name(&self) -> String {
        field_name(&self.node)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::Wire;
    use proptest::prelude::*;

    #[test]
    fn recorded_layout_is_packed_little_endian() {
        let h = MsgHeader {
            seq: 1,
            t_event_ns: 0x0102_0304_0506_0708,
            t_publish_ns: 3,
        };
        let b = h.to_wire();
        assert_eq!(b.len(), 24);
        assert_eq!(&b[8..16], &[8, 7, 6, 5, 4, 3, 2, 1]);
        assert_eq!(MsgHeader::struct_format(), "<QQQ");
        assert_eq!(FrameHeader::struct_format(), "<QQQIIIffIII");
        assert_eq!(VisionPose::struct_format(), "<ddd9ddIIII");
        assert_eq!(
            VisionBlobs::struct_format().len(),
            1 + 2 + 4 * MAX_BLOBS,
            "nested arrays expand element by element"
        );
    }

    #[test]
    fn decode_rejects_wrong_lengths() {
        let b = VisionPose::default().to_wire();
        assert!(matches!(
            VisionPose::from_wire(&b[..b.len() - 1]),
            Err(crate::wire::WireError::Truncated { needed: 1, .. })
        ));
        let mut long = b.clone();
        long.push(0);
        assert!(matches!(
            VisionPose::from_wire(&long),
            Err(crate::wire::WireError::TrailingBytes { extra: 1, .. })
        ));
    }

    #[test]
    fn health_names_are_cut_at_char_boundaries() {
        let h = Health::named("fusion");
        assert_eq!(h.node_name(), "fusion");
        let long = "ä".repeat(20); // 40 bytes
        assert_eq!(Health::named(&long).node_name(), "ä".repeat(16));
    }

    proptest! {
        #[test]
        fn fusion_pose_roundtrips_bit_exact(x in any::<f64>(), c in any::<[f64; 9]>(), s in any::<u32>(), age in any::<u64>()) {
            let p = FusionPose { x_m: x, covariance: c, state: s, age_of_last_fix_ns: age, ..Default::default() };
            let back = FusionPose::from_wire(&p.to_wire()).unwrap();
            prop_assert_eq!(back.to_wire(), p.to_wire());
        }

        #[test]
        fn decoding_any_bytes_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
            let _ = VisionBlobs::from_wire(&bytes);
            let _ = FrameHeader::from_wire(&bytes);
            let _ = Health::from_wire(&bytes);
            let _ = LogHeader::from_wire(&bytes);
        }
    }
}

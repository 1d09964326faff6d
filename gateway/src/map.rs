//! Register map v1 (docs/gateway.md): the pose and the system's health as sixteen-bit
//! registers, computed in one piece from one snapshot, so that one read never mixes two poses.
//! Pure functions: no sockets, no clock.

use agvloc_bus::payload::{FusionPose, STATE_DEAD_RECKONING, STATE_FAULT, STATE_TRACKING};

/// Register 0.
pub const MAP_VERSION: u16 = 1;
/// Registers 0–23: the pose block (read-only; function codes 03 and 04).
pub const POSE_BLOCK_LEN: u16 = 24;
/// First register of the command block (holding registers 100–108).
pub const COMMAND_START: u16 = 100;
/// Registers in the command block.
pub const COMMAND_LEN: u16 = 9;
/// The command block's result register (read-only).
pub const RESULT_REGISTER: u16 = 108;

/// Register 1 when the gateway itself declares a fault (no pose, a pose that cannot be used).
pub const STATE_GATEWAY_FAULT: u16 = STATE_FAULT as u16;

/// Register 2 bits.
pub mod status {
    /// The pose may be used for control (state 1 or 2).
    pub const POSE_VALID: u16 = 1 << 0;
    /// The camera / vision node reports healthy.
    pub const CAMERA_OK: u16 = 1 << 1;
    /// The platform node reports healthy.
    pub const PLATFORM_OK: u16 = 1 << 2;
    /// The IMU node reports healthy.
    pub const IMU_OK: u16 = 1 << 3;
    /// The PLC odometry node reports healthy.
    pub const ODOMETRY_OK: u16 = 1 << 4;
    /// The system runs with calibration files (the gateway's configuration says so).
    pub const CALIBRATED: u16 = 1 << 5;
    /// The target was seen within the last second.
    pub const TARGET_IN_VIEW: u16 = 1 << 6;
}

/// Register 17: why the pose is not usable (0 = none). Listed in docs/gateway.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[repr(u16)]
pub enum FaultCode {
    /// No fault.
    None = 0,
    /// No `fusion/pose` has arrived within the staleness limit (fusion node dead, bus gone).
    NoPose = 1,
    /// The fusion node reports state `fault`.
    FusionFault = 2,
    /// The newest pose holds a number that is not finite (never published; defensive).
    NotFinite = 3,
    /// The fusion node says the pose is lost (state 3): no vision for too long.
    Lost = 4,
}

/// How the f32 block (18–23) orders its words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum WordOrder {
    /// High word at the lower register (Siemens S7, the default).
    #[default]
    HighFirst,
    /// Low word at the lower register.
    LowFirst,
}

/// Health of the device nodes, as the status bits need it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceHealth {
    /// Camera / vision.
    pub camera: bool,
    /// Rotating platform.
    pub platform: bool,
    /// IMU.
    pub imu: bool,
    /// PLC odometry.
    pub odometry: bool,
}

/// Everything one read of the pose block is computed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// The newest `fusion/pose` and its event time (host ns), if one ever came.
    pub pose: Option<(FusionPose, u64)>,
    /// Poses received so far (the heartbeat is this, wrapped).
    pub poses_received: u64,
    /// Whether the newest pose is older than the staleness limit (or none came).
    pub stale: bool,
    /// Device health.
    pub devices: DeviceHealth,
    /// Whether the system runs calibrated.
    pub calibrated: bool,
}

fn saturate_i32(v: f64) -> i32 {
    if v.is_nan() {
        0
    } else {
        v.round().clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }
}

fn saturate_u16(v: f64) -> u16 {
    if v.is_nan() {
        u16::MAX
    } else {
        v.round().clamp(0.0, f64::from(u16::MAX)) as u16
    }
}

/// Yaw in degrees wrapped into (−180°, 180°].
pub fn wrap_deg(deg: f64) -> f64 {
    let mut d = deg % 360.0;
    if d <= -180.0 {
        d += 360.0;
    } else if d > 180.0 {
        d -= 360.0;
    }
    d
}

fn split_u32(v: u32) -> [u16; 2] {
    [(v >> 16) as u16, v as u16]
}

fn split_f32(v: f32, order: WordOrder) -> [u16; 2] {
    let [hi, lo] = split_u32(v.to_bits());
    match order {
        WordOrder::HighFirst => [hi, lo],
        WordOrder::LowFirst => [lo, hi],
    }
}

/// State, fault code and whether the pose is valid, from a snapshot.
pub fn judge(s: &Snapshot) -> (u16, FaultCode, bool) {
    let Some((p, _)) = &s.pose else {
        return (STATE_GATEWAY_FAULT, FaultCode::NoPose, false);
    };
    if s.stale {
        return (STATE_GATEWAY_FAULT, FaultCode::NoPose, false);
    }
    let finite = [
        p.x_m,
        p.y_m,
        p.yaw_rad,
        p.covariance[0],
        p.covariance[4],
        p.covariance[8],
    ]
    .iter()
    .all(|v| v.is_finite());
    if !finite {
        return (STATE_GATEWAY_FAULT, FaultCode::NotFinite, false);
    }
    match p.state {
        STATE_TRACKING | STATE_DEAD_RECKONING => (p.state as u16, FaultCode::None, true),
        STATE_FAULT => (STATE_GATEWAY_FAULT, FaultCode::FusionFault, false),
        3 => (3, FaultCode::Lost, false),
        other => (other.min(4) as u16, FaultCode::None, false),
    }
}

/// Registers 0–23 of a snapshot.
pub fn pose_block(s: &Snapshot, order: WordOrder) -> [u16; POSE_BLOCK_LEN as usize] {
    let mut r = [0u16; POSE_BLOCK_LEN as usize];
    let (state, fault, valid) = judge(s);
    r[0] = MAP_VERSION;
    r[1] = state;
    let mut bits = 0u16;
    if valid {
        bits |= status::POSE_VALID;
    }
    let d = s.devices;
    for (ok, bit) in [
        (d.camera, status::CAMERA_OK),
        (d.platform, status::PLATFORM_OK),
        (d.imu, status::IMU_OK),
        (d.odometry, status::ODOMETRY_OK),
        (s.calibrated, status::CALIBRATED),
    ] {
        if ok {
            bits |= bit;
        }
    }
    r[3] = s.poses_received as u16;
    r[17] = fault as u16;
    if let Some((p, t_ns)) = &s.pose {
        if !s.stale && p.age_of_last_fix_ns < 1_000_000_000 {
            bits |= status::TARGET_IN_VIEW;
        }
        let yaw_deg = wrap_deg(p.yaw_rad.to_degrees());
        let x = saturate_i32(p.x_m * 1e5) as u32;
        let y = saturate_i32(p.y_m * 1e5) as u32;
        // 180.0° is kept (the interval is closed there); −180.0° became +180.0° above.
        let yaw = saturate_i32(yaw_deg * 1e4) as u32;
        r[4..6].copy_from_slice(&split_u32(x));
        r[6..8].copy_from_slice(&split_u32(y));
        r[8..10].copy_from_slice(&split_u32(yaw));
        r[10..12].copy_from_slice(&split_u32((t_ns / 1_000_000) as u32));
        r[12] = saturate_u16(p.age_of_last_fix_ns as f64 * 1e-6);
        let sd = |v: f64| if v >= 0.0 { v.sqrt() } else { f64::NAN };
        r[13] = saturate_u16(sd(p.covariance[0]) * 1e5);
        r[14] = saturate_u16(sd(p.covariance[4]) * 1e5);
        r[15] = saturate_u16(sd(p.covariance[8]).to_degrees() * 1e4);
        r[16] = p.leds_used.min(u32::from(u16::MAX)) as u16;
        r[18..20].copy_from_slice(&split_f32(p.x_m as f32, order));
        r[20..22].copy_from_slice(&split_f32(p.y_m as f32, order));
        r[22..24].copy_from_slice(&split_f32(yaw_deg.to_radians() as f32, order));
    }
    r[2] = bits;
    r
}

/// Registers 0–23 read back into numbers (what a PLC program does with them).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Decoded {
    /// Register 0.
    pub map_version: u16,
    /// Register 1.
    pub state: u16,
    /// Register 1 as a word.
    pub state_name: &'static str,
    /// Register 2.
    pub status: u16,
    /// Bit 0 of register 2.
    pub pose_valid: bool,
    /// Register 3.
    pub heartbeat: u16,
    /// Registers 4–5, mm.
    pub x_mm: f64,
    /// Registers 6–7, mm.
    pub y_mm: f64,
    /// Registers 8–9, degrees.
    pub yaw_deg: f64,
    /// Registers 10–11, ms.
    pub pose_time_ms: u32,
    /// Register 12, ms.
    pub age_of_last_fix_ms: u16,
    /// Register 13, mm.
    pub sigma_x_mm: f64,
    /// Register 14, mm.
    pub sigma_y_mm: f64,
    /// Register 15, degrees.
    pub sigma_yaw_deg: f64,
    /// Register 16.
    pub leds_used: u16,
    /// Register 17.
    pub fault_code: u16,
    /// Registers 18–19, m.
    pub x_m_f32: f32,
    /// Registers 20–21, m.
    pub y_m_f32: f32,
    /// Registers 22–23, rad.
    pub yaw_rad_f32: f32,
}

/// The name of a state value (register 1).
pub fn state_name(state: u16) -> &'static str {
    match state {
        0 => "initialising",
        1 => "tracking",
        2 => "dead_reckoning",
        3 => "lost",
        4 => "fault",
        _ => "unknown",
    }
}

/// Decodes registers 0–23.
pub fn decode_pose_block(r: &[u16; POSE_BLOCK_LEN as usize], order: WordOrder) -> Decoded {
    let f = |i: usize| {
        let (hi, lo) = match order {
            WordOrder::HighFirst => (r[i], r[i + 1]),
            WordOrder::LowFirst => (r[i + 1], r[i]),
        };
        f32::from_bits((u32::from(hi) << 16) | u32::from(lo))
    };
    Decoded {
        map_version: r[0],
        state: r[1],
        state_name: state_name(r[1]),
        status: r[2],
        pose_valid: r[2] & status::POSE_VALID != 0,
        heartbeat: r[3],
        x_mm: f64::from(join_i32(r[4], r[5])) * 1e-2,
        y_mm: f64::from(join_i32(r[6], r[7])) * 1e-2,
        yaw_deg: f64::from(join_i32(r[8], r[9])) * 1e-4,
        pose_time_ms: (u32::from(r[10]) << 16) | u32::from(r[11]),
        age_of_last_fix_ms: r[12],
        sigma_x_mm: f64::from(r[13]) * 1e-2,
        sigma_y_mm: f64::from(r[14]) * 1e-2,
        sigma_yaw_deg: f64::from(r[15]) * 1e-4,
        leds_used: r[16],
        fault_code: r[17],
        x_m_f32: f(18),
        y_m_f32: f(20),
        yaw_rad_f32: f(22),
    }
}

/// A command of the command block (register 100).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// 1: set the pose to (101–106).
    SetPose {
        /// x, m.
        x_m: f64,
        /// y, m.
        y_m: f64,
        /// yaw, rad.
        yaw_rad: f64,
    },
    /// 2: reset the filter.
    ResetFilter,
    /// 3: start a target search.
    StartTargetSearch,
}

/// Register 108: the result of the last command (0 ok).
pub mod result {
    /// Executed.
    pub const OK: u16 = 0;
    /// Register 100 holds no known command.
    pub const UNKNOWN_COMMAND: u16 = 1;
    /// The arguments (101–106) are out of range.
    pub const BAD_ARGUMENTS: u16 = 2;
    /// No node takes commands (nobody subscribes to `gateway/command`).
    pub const NOT_DELIVERED: u16 = 3;
    /// Handed to the bus, not yet confirmed.
    pub const PENDING: u16 = 0xFFFE;
    /// Waiting for a command (nothing executed yet).
    pub const NONE_YET: u16 = 0xFFFF;
}

fn join_i32(hi: u16, lo: u16) -> i32 {
    ((u32::from(hi) << 16) | u32::from(lo)) as i32
}

/// The command that registers 100–106 describe, or the result code that refuses it.
pub fn decode_command(regs: &[u16; COMMAND_LEN as usize]) -> Result<Command, u16> {
    match regs[0] {
        1 => {
            let x = f64::from(join_i32(regs[1], regs[2])) * 1e-5;
            let y = f64::from(join_i32(regs[3], regs[4])) * 1e-5;
            let yaw_deg = f64::from(join_i32(regs[5], regs[6])) * 1e-4;
            if !(yaw_deg > -180.0 && yaw_deg <= 180.0) {
                return Err(result::BAD_ARGUMENTS);
            }
            Ok(Command::SetPose {
                x_m: x,
                y_m: y,
                yaw_rad: yaw_deg.to_radians(),
            })
        }
        2 => Ok(Command::ResetFilter),
        3 => Ok(Command::StartTargetSearch),
        _ => Err(result::UNKNOWN_COMMAND),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x_m: f64, y_m: f64, yaw_rad: f64) -> FusionPose {
        FusionPose {
            x_m,
            y_m,
            yaw_rad,
            covariance: [1e-6, 0.0, 0.0, 0.0, 4e-6, 0.0, 0.0, 0.0, 1e-8],
            age_of_last_fix_ns: 150_000_000,
            state: STATE_TRACKING,
            leds_used: 16,
            ..Default::default()
        }
    }

    fn snap(p: FusionPose) -> Snapshot {
        Snapshot {
            pose: Some((p, 12_345_678_900_000)),
            poses_received: 70_000,
            stale: false,
            devices: DeviceHealth {
                camera: true,
                platform: true,
                imu: true,
                odometry: false,
            },
            calibrated: true,
        }
    }

    fn i32_at(r: &[u16], i: usize) -> i32 {
        join_i32(r[i], r[i + 1])
    }

    #[test]
    fn the_pose_is_scaled_as_the_map_says() {
        let r = pose_block(&snap(pose(12.345_678, -3.5, 0.5)), WordOrder::HighFirst);
        assert_eq!(r[0], 1);
        assert_eq!(r[1], 1);
        assert_eq!(
            r[2], 0b110_1111,
            "valid, camera, platform, imu, calibrated, in view"
        );
        assert_eq!(r[3], (70_000u64 % 65_536) as u16);
        assert_eq!(i32_at(&r, 4), 1_234_568);
        assert_eq!(i32_at(&r, 6), -350_000);
        assert_eq!(i32_at(&r, 8), (0.5f64.to_degrees() * 1e4).round() as i32);
        assert_eq!(
            (u32::from(r[10]) << 16) | u32::from(r[11]),
            (12_345_678_900_000u64 / 1_000_000) as u32
        );
        assert_eq!(r[12], 150);
        assert_eq!((r[13], r[14]), (100, 200), "σ 1 mm and 2 mm in 0.01 mm");
        assert_eq!(r[15], (1e-4f64.to_degrees() * 1e4).round() as u16);
        assert_eq!((r[16], r[17]), (16, 0));
        let f = |i: usize| f32::from_bits((u32::from(r[i]) << 16) | u32::from(r[i + 1]));
        assert_eq!(f(18), 12.345_678f32);
        assert_eq!(f(20), -3.5f32);
        assert_eq!(f(22), 0.5f32);
        let low = pose_block(&snap(pose(12.345_678, -3.5, 0.5)), WordOrder::LowFirst);
        assert_eq!((low[18], low[19]), (r[19], r[18]));
        let d = decode_pose_block(&low, WordOrder::LowFirst);
        assert_eq!(
            (d.x_m_f32, d.state_name, d.pose_valid),
            (12.345_678f32, "tracking", true)
        );
        assert!((d.x_mm - 12_345.68).abs() < 1e-9 && (d.sigma_y_mm - 2.0).abs() < 1e-12);
    }

    #[test]
    fn every_scaled_field_saturates_and_yaw_is_in_the_half_open_interval() {
        let mut p = pose(1e9, -1e9, std::f64::consts::PI);
        p.covariance = [1e6, 0.0, 0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0, 1e6];
        p.age_of_last_fix_ns = u64::MAX;
        let s = snap(p);
        // A non-finite covariance is not published as valid.
        assert_eq!(judge(&s).1, FaultCode::NotFinite);
        p.covariance[4] = 1e6;
        let r = pose_block(&snap(p), WordOrder::HighFirst);
        assert_eq!(i32_at(&r, 4), i32::MAX);
        assert_eq!(i32_at(&r, 6), i32::MIN);
        assert_eq!(i32_at(&r, 8), 1_800_000, "+180°");
        assert_eq!(
            (r[12], r[13], r[14], r[15]),
            (65_535, 65_535, 65_535, 65_535)
        );
        assert_eq!(r[2] & status::TARGET_IN_VIEW, 0);
        for (rad, want) in [
            (-std::f64::consts::PI, 1_800_000),
            (3.0 * std::f64::consts::PI, 1_800_000),
        ] {
            let r = pose_block(&snap(pose(0.0, 0.0, rad)), WordOrder::HighFirst);
            assert_eq!(i32_at(&r, 8), want, "{rad}");
        }
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(540.0), 180.0);
        assert_eq!(wrap_deg(-190.0), 170.0);
    }

    #[test]
    fn a_stale_or_missing_pose_is_a_fault_never_valid() {
        let mut s = snap(pose(1.0, 2.0, 0.0));
        s.stale = true;
        let r = pose_block(&s, WordOrder::HighFirst);
        assert_eq!(
            (r[1], r[2] & status::POSE_VALID, r[17]),
            (4, 0, FaultCode::NoPose as u16)
        );
        assert_eq!(r[2] & status::TARGET_IN_VIEW, 0);
        s.pose = None;
        let r = pose_block(&s, WordOrder::HighFirst);
        assert_eq!((r[1], r[2] & status::POSE_VALID, r[17]), (4, 0, 1));
        let mut p = pose(1.0, 2.0, 0.0);
        p.state = 3;
        let r = pose_block(&snap(p), WordOrder::HighFirst);
        assert_eq!(
            (r[1], r[2] & status::POSE_VALID, r[17]),
            (3, 0, FaultCode::Lost as u16)
        );
        p.state = STATE_DEAD_RECKONING;
        let r = pose_block(&snap(p), WordOrder::HighFirst);
        assert_eq!((r[1], r[2] & status::POSE_VALID), (2, 1));
    }

    #[test]
    fn commands_decode_with_their_arguments_or_a_result_code() {
        let x = (-1_234_567i32) as u32;
        let regs = [1, (x >> 16) as u16, x as u16, 0, 500, 0x001B, 0x7740, 9, 0];
        match decode_command(&regs).unwrap() {
            Command::SetPose { x_m, y_m, yaw_rad } => {
                assert!((x_m + 12.345_67).abs() < 1e-9);
                assert!((y_m - 0.005).abs() < 1e-12);
                assert!((yaw_rad.to_degrees() - 180.0).abs() < 1e-9);
            }
            c => panic!("{c:?}"),
        }
        let mut bad = regs;
        bad[5] = 0x001B;
        bad[6] = 0x7741; // 180.0001°
        assert_eq!(decode_command(&bad), Err(result::BAD_ARGUMENTS));
        assert_eq!(
            decode_command(&[2, 0, 0, 0, 0, 0, 0, 0, 0]),
            Ok(Command::ResetFilter)
        );
        assert_eq!(
            decode_command(&[7, 0, 0, 0, 0, 0, 0, 0, 0]),
            Err(result::UNKNOWN_COMMAND)
        );
    }
}

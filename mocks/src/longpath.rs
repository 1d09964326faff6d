//! The long path (`agvloc sim --scenario long-path`): an AGV driving along a fuselage-sized
//! area past a row of targets and around its nose, handing over from target to target
//! (docs/accuracy.md, "The long path").
//!
//! - **The path** (control centre): from (0, 0) facing +x, 44 m straight on at 0.3 m/s, a 90°
//!   left turn of 5 m radius around the nose (7.9 m), 6 m straight on along +y: 57.9 m in
//!   193 s, after the scenario's standstill. An assumption: the side of an A320-sized fuselage
//!   (37.6 m) and its nose, at the painting robot's working speed.
//! - **The targets**: five on stands along the outer side of the path, 6.5 m to its right,
//!   10 m apart, facing it; one at the corner facing the turn; one beyond the nose facing back
//!   along +x. Placed so that one camera always has a target in the 3.5–10 m band within 45° of
//!   its normal, with the overlaps the hand-over needs (docs/targets.md, "Placement along a
//!   path").
//! - **Their placement error**: each target is placed as `agvloc calibrate target` places it —
//!   the laser tracker measures its five ball seats, 30 µm σ per coordinate (the Leica AT901's
//!   MPE ±(15 µm + 6 µm/m) at 8 m as 2σ, as in the calibration procedure), and the SVD fit
//!   (`agvloc_fusion::calibration::place_target`) gives where the system believes it stands.
//!   The seats' coordinates on the board come from the CMM, taken as exact (µm-level).

use crate::sensors::{HallTarget, Target};
use crate::world::{Segment, Trajectory};
use agvloc_fusion::kinematics::Twist;
use nalgebra::{Rotation3, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The targets: id, centre x, y (m), and the direction their normal points to (degrees).
pub const TARGETS: [(u16, f64, f64, f64); 7] = [
    (1, 2.0, -6.5, 90.0),
    (2, 12.0, -6.5, 90.0),
    (3, 22.0, -6.5, 90.0),
    (4, 32.0, -6.5, 90.0),
    (5, 42.0, -6.5, 90.0),
    (6, 54.0, -3.0, 135.0),
    (7, 58.0, 10.0, 180.0),
];

/// The ball seats on a board, in its own frame (x along its normal, y across, z up), m: the
/// four corners of the 560 × 320 mm board and one below the centre, 30 mm proud.
pub const BALL_SEATS_M: [(f64, f64, f64); 5] = [
    (0.0, 0.28, 0.16),
    (0.0, -0.28, 0.16),
    (0.0, 0.28, -0.16),
    (0.0, -0.28, -0.16),
    (0.03, 0.0, -0.12),
];

/// The laser tracker's σ per coordinate, m (see the module's text).
pub const TRACKER_SD_M: f64 = 30e-6;

/// Height of the boards' centres above the floor, m (the tracker's world frame).
const BOARD_HEIGHT_M: f64 = 1.0;

/// The path's speed, m/s, and the turn's radius, m.
const SPEED_MPS: f64 = 0.3;
const TURN_RADIUS_M: f64 = 5.0;

/// The long path, without the standstill before it.
pub fn path() -> Trajectory {
    let seg = |t0_s: f64, t1_s: f64, omega_radps: f64| Segment {
        t0_s,
        t1_s,
        twist: Twist {
            vx_mps: SPEED_MPS,
            vy_mps: 0.0,
            omega_radps,
        },
    };
    let straight = 44.0 / SPEED_MPS;
    let omega = SPEED_MPS / TURN_RADIUS_M;
    let turn = std::f64::consts::FRAC_PI_2 / omega;
    let last = 6.0 / SPEED_MPS;
    Trajectory {
        start: Vector3::zeros(),
        segments: vec![
            seg(0.0, straight, 0.0),
            seg(straight, straight + turn, omega),
            seg(straight + turn, straight + turn + last, 0.0),
        ],
        ramp_s: 1.0,
        target_m: Vector2::new(TARGETS[0].1, TARGETS[0].2),
        camera_forward_m: crate::calibration::drawn_mounting().rotation_centre_body_m[0],
    }
}

/// The targets where they really stand.
pub fn placed() -> Vec<(u16, Target)> {
    TARGETS
        .iter()
        .map(|&(id, x, y, deg)| {
            (
                id,
                Target {
                    centre_m: Vector2::new(x, y),
                    normal_rad: deg.to_radians(),
                },
            )
        })
        .collect()
}

/// Where the system believes `target` stands after `calibrate target`'s fit to its ball seats
/// measured with the tracker's noise from `rng`.
pub fn calibrated(target: &Target, rng: &mut ChaCha8Rng) -> Target {
    let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), target.normal_rad);
    let centre = Vector3::new(target.centre_m[0], target.centre_m[1], BOARD_HEIGHT_M);
    let mut n = || -> f64 { StandardNormal.sample(rng) };
    let balls: Vec<(Vector3<f64>, Vector3<f64>)> = BALL_SEATS_M
        .iter()
        .map(|&(x, y, z)| {
            let cmm = Vector3::new(x, y, z);
            let world = turn * cmm + centre + Vector3::new(n(), n(), n()) * TRACKER_SD_M;
            (cmm, world)
        })
        .collect();
    match agvloc_fusion::calibration::place_target(&balls) {
        Ok(p) => {
            let axis = p.transform.r * Vector3::x();
            Target {
                centre_m: p.transform.t.fixed_rows::<2>(0).into_owned(),
                normal_rad: axis[1].atan2(axis[0]),
            }
        }
        // Five seats at the corners of a board never lie on a line.
        Err(_) => *target,
    }
}

/// What [`hall`] mixes into the seed for the placements' noise.
const PLACEMENT_SEED: u64 = 0x504c_4143_454d_454e;

/// The hall of `seed`: every target where it stands and where its calibration puts it.
pub fn hall(seed: u64) -> Vec<HallTarget> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ PLACEMENT_SEED);
    placed()
        .into_iter()
        .map(|(id, placed)| HallTarget {
            id,
            placed,
            believed: calibrated(&placed, &mut rng),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_fusion::handover::HandoverConfig;

    #[test]
    fn the_path_is_long_and_ends_past_the_nose() {
        let tr = path();
        let s = tr.sample(0.1);
        let length: f64 = s
            .windows(2)
            .map(|w| (w[1].pose - w[0].pose).fixed_rows::<2>(0).norm())
            .sum();
        assert!((length - 57.85).abs() < 0.5, "{length} m");
        let end = s.last().unwrap().pose;
        assert!(
            (end[0] - 49.0).abs() < 0.3 && (end[1] - 11.0).abs() < 0.3,
            "{end}"
        );
        assert!((end[2] - std::f64::consts::FRAC_PI_2).abs() < 0.01);
    }

    #[test]
    fn each_camera_has_a_target_in_view_all_along_the_path() {
        // What the placement promises: from where the drawings put either camera, some target
        // is always 3.5–10 m away within 45° of its normal.
        let c = HandoverConfig {
            max_view_rad: 45f64.to_radians(),
            ..HandoverConfig::default()
        };
        let targets: Vec<_> = hall(1).iter().map(HallTarget::placement).collect();
        for forward in [2.83, -2.83] {
            for s in path().sample(0.1) {
                let (sn, cs) = s.pose[2].sin_cos();
                let cam = Vector2::new(s.pose[0] + forward * cs, s.pose[1] + forward * sn);
                assert!(
                    targets.iter().any(|t| c.in_view(t, &cam)),
                    "camera {forward} m at {} s ({cam}) sees none",
                    s.t_s
                );
            }
        }
    }

    #[test]
    fn placements_are_off_by_what_the_tracker_allows() {
        // Over many boards: the centre within tens of µm, the normal within ~0.1 mrad; never
        // exact.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let t = placed()[0].1;
        let (mut pos2, mut yaw2) = (0.0, 0.0);
        let n = 400;
        for _ in 0..n {
            let b = calibrated(&t, &mut rng);
            pos2 += (b.centre_m - t.centre_m).norm_squared();
            yaw2 += (b.normal_rad - t.normal_rad).powi(2);
        }
        let (pos, yaw) = ((pos2 / n as f64).sqrt(), (yaw2 / n as f64).sqrt());
        // σ of the centroid of 5 seats per axis, 2 axes: 30 µm·√(2/5) ≈ 19 µm; the yaw from
        // seats ±0.28 m across: 30 µm / √(4·0.28²) ≈ 54 µrad.
        assert!(pos > 10e-6 && pos < 30e-6, "{pos}");
        assert!(yaw > 35e-6 && yaw < 80e-6, "{yaw}");
        let h = hall(3);
        assert_eq!(h.len(), 7);
        assert!(h.iter().all(|t| t.placed != t.believed));
        assert_eq!(hall(3), h, "the same seed, the same hall");
    }
}

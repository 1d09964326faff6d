//! The vision pipeline on rendered frames (`mocks::render`): over 3.5–10 m, view angles to
//! ±45° and roll to ±15°, with and without occlusion and reflections, every frame's LED ids
//! are right, the blob centres are within 0.02 px RMS of the truth, and the pose is where the
//! camera was.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agvloc_fusion::blobs::{detect, DetectorConfig, Image};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::Target;
use agvloc_fusion::vision::{correspond, rotation_centre_pose, Calibration, VisionConfig};
use agvloc_mocks::render::{render, RenderConfig};
use nalgebra::{Vector2, Vector3};

/// The camera `d` m from the target at `bearing` off its normal, looking at it, rolled.
fn view(d: f64, bearing_deg: f64, roll_deg: f64) -> Pose {
    let b = bearing_deg.to_radians();
    let c = Vector3::new(d * b.cos(), d * b.sin(), 0.15);
    let to_target = -c;
    let yaw = to_target[1].atan2(to_target[0]);
    let pitch = (to_target[2] / to_target.norm()).asin();
    Pose::looking(c, yaw, pitch, roll_deg.to_radians())
}

#[test]
fn rendered_frames_give_the_right_leds_centres_and_pose() {
    let camera = Camera::default();
    let target = Target::default();
    let config = VisionConfig::default();
    let mut sq = 0.0;
    let mut n = 0usize;
    let mut overlapped = 0usize;
    let views = [
        (3.5, 0.0, 0.0),
        (4.5, 30.0, -8.0),
        (6.0, -45.0, 15.0),
        (7.5, 20.0, -15.0),
        (10.0, 40.0, 5.0),
        (10.0, -10.0, 0.0),
    ];
    for (k, &(d, bearing, roll)) in views.iter().enumerate() {
        // Clean; 4 LEDs occluded with 5 spurious spots; 10 occluded (6 left) with 5 spurious.
        let hidden: [&[u32]; 3] = [&[], &[1, 6, 11, 13], &[0, 2, 3, 5, 7, 8, 10, 12, 14, 15]];
        for (level, occluded) in hidden.iter().enumerate() {
            let busy = level > 0;
            let pose = view(d, bearing, roll);
            let rc = RenderConfig {
                seed: 100 + k as u64 + 10 * level as u64,
                occluded: occluded.to_vec(),
                reflections: if busy { 2 } else { 0 },
                lamps: if busy { 3 } else { 0 },
                ..RenderConfig::default()
            };
            let frame = render(&camera, &target, &pose, &rc);
            let img = Image::new(frame.width, frame.height, &frame.pixels).unwrap();
            let blobs = detect(&img, &DetectorConfig::default());
            let c = correspond(&camera, &target, &blobs, None, &config).unwrap_or_else(|e| {
                panic!("{d} m {bearing}° roll {roll}° hidden {occluded:?}: {e}")
            });
            // Every visible LED found, each with its own blob.
            assert_eq!(
                c.pairs.len(),
                frame.leds.len(),
                "{d} m {bearing}° {roll}° {busy}"
            );
            for &(led, blob) in &c.pairs {
                let id = target.leds[led].id;
                let truth = frame.leds.iter().find(|l| l.0 == id).unwrap().1;
                // A spurious spot overlapping an LED's spot shifts its centre: such LEDs are
                // counted for their ids, not for the centre accuracy.
                if frame.spurious.iter().any(|s| (s - truth).norm() < 10.0) {
                    overlapped += 1;
                    continue;
                }
                let e = blobs[blob].centre - truth;
                assert!(e.norm() < 0.1, "LED {id}: {e}");
                sq += e.norm_squared();
                n += 1;
            }
            // The camera's place within 4σ of the covariance PnP reports for it (at 10 m
            // head-on a lateral shift and a turn look alike: σ is large there, and says so).
            let origin = Vector2::zeros();
            let (x, cov) =
                rotation_centre_pose(&c.solution, 0.0, 0.0, &Calibration::default(), &origin);
            let e = Vector2::new(x[0], x[1]) - pose.camera_centre().fixed_rows::<2>(0);
            let m2 =
                (e.transpose() * cov.fixed_view::<2, 2>(0, 0).try_inverse().unwrap() * e)[(0, 0)];
            eprintln!(
                "{d} m {bearing}° {roll}° hidden {}: {} LEDs, camera {:.2} mm off ({:.1}σ), {:.3} px RMS",
                occluded.len(),
                c.pairs.len(),
                e.norm() * 1e3,
                m2.sqrt(),
                c.solution.rms_px
            );
            assert!(
                m2 < 16.0,
                "camera {} mm off, {:.1}σ",
                e.norm() * 1e3,
                m2.sqrt()
            );
        }
    }
    let rms = (sq / n as f64).sqrt();
    eprintln!(
        "blob centre RMS over {n} LEDs: {rms:.4} px ({overlapped} overlapped by a spurious spot)"
    );
    assert!(overlapped <= 2);
    assert!(rms <= 0.02, "centre RMS {rms} px");
}

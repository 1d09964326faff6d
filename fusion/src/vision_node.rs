//! The vision node's logic without the bus (`agvloc vision` and the simulator's rendered vision
//! both run it): camera frames and platform angles in, blobs and the rotation centre's pose
//! out, each stamped with the frame's exposure time.
//!
//! - **Tracking.** After a fix, the next frame is searched only in windows around the LEDs
//!   the last pose predicts (docs/design.md §3.1's ROI mode) and matched from that pose; when that does
//!   not verify, the whole frame is searched and matched from nothing.
//! - **Platform angle at the exposure.** The platform reports at 10 Hz, the camera exposes at
//!   25 Hz: the angle is interpolated between the readings around the exposure (wrapping at a
//!   turn). A frame is held until a reading after its exposure has come, or until
//!   [`VisionCore::MAX_WAIT_NS`] of message time has passed; then the angle is carried on from
//!   the last two readings. Without any reading within 0.5 s of the exposure the frame gives no
//!   pose ([`FrameError::NoPlatformAngle`]).
//! - **Not while the head turns to another target.** A frame exposed while the head turns
//!   faster than [`VisionCore::MAX_PLATFORM_DPS`] (the readings around it, or the two before
//!   it, say how fast), or next to a reading taken while the head was still more than
//!   [`VisionCore::GOTO_DEG`] from the angle it was sent to ([`VisionCore::platform_toward`]: a
//!   turn that starts or ends between two readings averages to less), gives no pose
//!   ([`FrameError::PlatformTurning`]). In a hand-over's turn (30°/s) a reading's time is
//!   uncertain by a few milliseconds (the reply's transmission and reading: 7 bytes of Pelco-D
//!   are 7.3 ms at 9600 Bd), which is 0.1–0.2° of angle: 2–3 mrad of yaw, 15–25 mm across the
//!   line of sight at 8 m, far beyond the frame's own error, and the head stops between two
//!   readings. The servo following a target by speed turns at the AGV's yaw rate plus the
//!   bearing's, a few degrees a second, and its search sweep at 9.5°/s; neither is affected.

use crate::blobs::{detect, detect_in, Blob, Image, Pixel, Window};
use crate::camera::Camera;
use crate::pnp::Pose;
use crate::sr_cdkf::wrap;
use crate::target::TargetSet;
use crate::vision::{
    correspond_set, rotation_centre_pose, track_set, Calibration, Identified, Method, VisionConfig,
};
use nalgebra::{Matrix3, Vector2, Vector3};
use std::collections::VecDeque;

/// A pose from one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// The rotation centre `[x, y, θ]` in the world, θ the AGV's yaw.
    pub pose: Vector3<f64>,
    /// Its covariance.
    pub cov: Matrix3<f64>,
    /// LEDs used.
    pub leds_used: usize,
    /// Their reprojection RMS, px.
    pub rms_px: f64,
    /// How the LEDs were matched.
    pub method: Method,
    /// The platform angle used, rad.
    pub platform_rad: f64,
    /// The id of the target seen (its `targets.toml` id; 1 for a single `target.toml`).
    pub target_id: u32,
}

/// Why a frame gave no pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// Vision found no pose in the image.
    #[error(transparent)]
    Vision(#[from] crate::vision::VisionError),
    /// No platform reading near the exposure.
    #[error("no platform angle within 0.5 s of the exposure")]
    NoPlatformAngle,
    /// The head was turning to another angle at the exposure.
    #[error("the platform was turning at the exposure ({rate_dps:.1}°/s, or on its way to a commanded angle)")]
    PlatformTurning {
        /// Its rate, °/s.
        rate_dps: f64,
    },
}

/// What one frame gave.
#[derive(Debug, Clone)]
pub struct FrameOutput {
    /// Its exposure time, ns.
    pub t_ns: u64,
    /// The blobs found.
    pub blobs: Vec<Blob>,
    /// The pose, or why there is none.
    pub fix: Result<Fix, FrameError>,
}

/// The platform's angle at an exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Angle {
    /// The angle, rad.
    rad: f64,
    /// Its rate, rad/ns.
    rate: f64,
    /// Whether a reading around the exposure was taken while the head turned to a commanded
    /// angle.
    goto: bool,
}

/// A frame whose blobs and correspondence are known, waiting for its platform angle.
type Pending = (
    u64,
    Vec<Blob>,
    Result<Identified, crate::vision::VisionError>,
);

/// The vision node.
#[derive(Debug, Clone)]
pub struct VisionCore {
    camera: Camera,
    targets: TargetSet,
    /// Per target (the set's order), the centre the calibration's correction turns about
    /// (default: its LEDs' centroid).
    pub target_centres_m: Vec<Vector2<f64>>,
    calibration: Calibration,
    config: VisionConfig,
    /// The detector for 16-bit frames (the thresholds scaled).
    detector16: crate::blobs::DetectorConfig,
    platform_sd_rad: f64,
    /// The last pose and the target it was of.
    last: Option<(usize, Pose)>,
    /// The platform's readings: time, angle (rad), whether the head was on its way to an angle
    /// more than [`VisionCore::GOTO_DEG`] away.
    platform: VecDeque<(u64, f64, bool)>,
    /// Blobs found, kept while a frame waits for its platform angle.
    pending: VecDeque<Pending>,
}

impl VisionCore {
    /// How long a frame waits for a platform reading after its exposure, ns (message time).
    pub const MAX_WAIT_NS: u64 = 150_000_000;
    /// ROI half-size around a predicted LED, px.
    const ROI_PX: f64 = 16.0;

    /// A node for `camera` watching `targets` (a [`TargetSet`], or one
    /// [`Target`](crate::target::Target)), with `calibration`; the platform reads in steps of
    /// `platform_step_rad` (its quantisation enters the yaw's variance). `config`'s detector is
    /// for 8-bit frames; 16-bit frames are detected with its thresholds scaled by 256.
    pub fn new(
        camera: Camera,
        targets: impl Into<TargetSet>,
        calibration: Calibration,
        config: VisionConfig,
        platform_step_rad: f64,
    ) -> Self {
        let targets = targets.into();
        Self {
            target_centres_m: targets.targets().iter().map(|t| t.centre_m.xy()).collect(),
            camera,
            targets,
            calibration,
            detector16: config.detector.for_mono16(),
            config,
            platform_sd_rad: platform_step_rad / 12f64.sqrt(),
            last: None,
            platform: VecDeque::new(),
            pending: VecDeque::new(),
        }
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    fn detector<P: Pixel>(&self) -> &crate::blobs::DetectorConfig {
        if P::BITS > 8 {
            &self.detector16
        } else {
            &self.config.detector
        }
    }

    /// Forgets the last pose: the next frame is searched whole.
    pub fn lose_track(&mut self) {
        self.last = None;
    }

    /// A platform reading (its time, its angle in rad) of a head at rest or following by speed;
    /// returns the frames it completes.
    pub fn platform(&mut self, t_ns: u64, angle_rad: f64) -> Vec<FrameOutput> {
        self.platform_toward(t_ns, angle_rad, angle_rad)
    }

    /// A platform reading with the angle the head was last sent to (`platform/state`'s
    /// `target_angle_deg`, rad): more than [`Self::GOTO_DEG`] from its angle and moved since the
    /// reading before, the head is turning to it, and the frames exposed next to this reading
    /// give no pose. Returns the frames it completes.
    pub fn platform_toward(
        &mut self,
        t_ns: u64,
        angle_rad: f64,
        target_rad: f64,
    ) -> Vec<FrameOutput> {
        if !angle_rad.is_finite() {
            return Vec::new();
        }
        let at = self.platform.partition_point(|(t, _, _)| *t <= t_ns);
        if at > 0 && self.platform[at - 1].0 == t_ns {
            return self.flush(t_ns, false);
        }
        // Short of where it was sent and still moving: on its way. (A head that stopped short,
        // at a mechanical stop, is not turning.)
        let short = target_rad.is_finite()
            && wrap(target_rad - angle_rad).abs() > Self::GOTO_DEG.to_radians();
        let moved = at
            .checked_sub(1)
            .map(|i| self.platform[i].1)
            .is_some_and(|a| wrap(angle_rad - a).abs() > Self::MOVED_DEG.to_radians());
        let goto = short && moved;
        self.platform.insert(at, (t_ns, angle_rad, goto));
        // Two seconds are enough for any frame still to come.
        while self
            .platform
            .front()
            .is_some_and(|(t, _, _)| t_ns.saturating_sub(*t) > 2_000_000_000)
        {
            self.platform.pop_front();
        }
        self.flush(t_ns, false)
    }

    /// A frame exposed at `t_ns`: its blobs are found now; it is finished (pose and all) as
    /// soon as the platform's angle at its exposure is known. Returns the frames finished.
    pub fn frame<P: Pixel>(&mut self, t_ns: u64, image: &Image<'_, P>) -> Vec<FrameOutput> {
        self.frame_in_window(t_ns, image, [0, 0])
    }

    /// A frame read from a sensor window whose first pixel is the sensor's `offset` (column,
    /// row): found and matched exactly as a full frame would be, its blobs in sensor pixels.
    pub fn frame_in_window<P: Pixel>(
        &mut self,
        t_ns: u64,
        image: &Image<'_, P>,
        offset: [usize; 2],
    ) -> Vec<FrameOutput> {
        let shift = Vector2::new(offset[0] as f64, offset[1] as f64);
        let tracked = self.last.and_then(|last| self.track(image, last, shift));
        let (blobs, c) = match tracked {
            Some((blobs, c)) => (blobs, Ok(c)),
            None => {
                let mut blobs = detect(image, self.detector::<P>());
                for b in &mut blobs {
                    b.centre += shift;
                }
                let c = correspond_set(&self.camera, &self.targets, &blobs, None, &self.config);
                (blobs, c)
            }
        };
        self.last = c
            .as_ref()
            .ok()
            .map(|c| (c.target, c.correspondence.solution.pose));
        self.pending.push_back((t_ns, blobs, c));
        self.flush(t_ns, false)
    }

    /// Finishes every frame still waiting, with the angles known now.
    pub fn finish(&mut self) -> Vec<FrameOutput> {
        self.flush(u64::MAX, true)
    }

    /// Tracking: ROI detection around the LEDs the last pose predicts (of every target it
    /// puts in view: a hand-over is tracked too), matched from it; `None` unless it verifies
    /// as tracking.
    fn track<P: Pixel>(
        &self,
        image: &Image<'_, P>,
        last: (usize, Pose),
        shift: Vector2<f64>,
    ) -> Option<(Vec<Blob>, Identified)> {
        let (target, pose) = last;
        let windows: Vec<Window> = self
            .targets
            .targets()
            .iter()
            .flat_map(|t| &t.leds)
            .filter_map(|l| self.camera.project(&pose.to_camera(&l.position_m)))
            .filter_map(|p| Window::around(p - shift, Self::ROI_PX, image.width, image.height))
            .collect();
        let mut blobs = detect_in(image, &windows, self.detector::<P>());
        for b in &mut blobs {
            b.centre += shift;
        }
        // Tracking only: when it fails, the caller searches the whole frame.
        let c = track_set(
            &self.camera,
            &self.targets,
            &blobs,
            target,
            &pose,
            &self.config,
        )?;
        Some((blobs, c))
    }

    /// A frame exposed while the head turns faster than this gives no pose, °/s (see the
    /// module's text).
    pub const MAX_PLATFORM_DPS: f64 = 15.0;

    /// A moving head further than this from the angle it was last sent to is turning to it (a
    /// hand-over's or a re-aim's move), degrees. The platform node follows a target by speed
    /// (`pan_speed_dps`; `platform/state` then gives the angle itself as the target) or by
    /// small absolute moves, within 2°, as the give-way rule reads it (`AIM_TURNING_DEG`). (A
    /// whole-hall run with 0.1° refused every frame of a servo following by small moves.)
    pub const GOTO_DEG: f64 = 2.0;

    /// A head whose reading changed by more than this since the one before is moving, degrees
    /// (half its resolution; `platform/state`'s `moving` uses the same).
    pub const MOVED_DEG: f64 = 0.005;

    /// The platform's angle at `t_ns`, its rate there (rad, rad/ns), and whether either reading
    /// around it was taken while the head turned to a commanded angle: interpolated between the
    /// readings around it, or carried on from the last two when `force` (or the newest is past
    /// the wait); `None` when it cannot be known yet (or ever).
    fn angle_at(&self, t_ns: u64, now_ns: u64, force: bool) -> Option<Result<Angle, FrameError>> {
        let at = self.platform.partition_point(|(t, _, _)| *t <= t_ns);
        let near = |t: u64| t.abs_diff(t_ns) <= 500_000_000;
        // The rate between reading `i` and the one before it, if that one is near.
        let rate_before = |i: usize| {
            let (t1, a1, _) = self.platform[i];
            i.checked_sub(1)
                .map(|j| self.platform[j])
                .filter(|(t0, _, _)| t1 > *t0 && t1 - t0 <= 500_000_000)
                .map_or(0.0, |(t0, a0, _)| wrap(a1 - a0) / ((t1 - t0) as f64))
        };
        let angle = |rad: f64, rate: f64, goto: bool| Some(Ok(Angle { rad, rate, goto }));
        match (
            at.checked_sub(1).map(|i| self.platform[i]),
            self.platform.get(at),
        ) {
            (Some((t0, a0, g0)), Some(&(t1, a1, g1))) if near(t0) && near(t1) => {
                let f = (t_ns - t0) as f64 / (t1 - t0).max(1) as f64;
                let rate = wrap(a1 - a0) / (t1 - t0).max(1) as f64;
                angle(wrap(a0 + f * wrap(a1 - a0)), rate, g0 || g1)
            }
            (Some((t0, a0, g0)), _) if t0 == t_ns => angle(a0, rate_before(at - 1), g0),
            _ if !(force || now_ns.saturating_sub(t_ns) >= Self::MAX_WAIT_NS) => None,
            (Some((t0, a0, g0)), _) if near(t0) => {
                // Carried on from the last two readings.
                let rate = rate_before(at - 1);
                angle(wrap(a0 + rate * (t_ns - t0) as f64), rate, g0)
            }
            (_, Some(&(t1, a1, g1))) if near(t1) => angle(a1, 0.0, g1),
            _ => Some(Err(FrameError::NoPlatformAngle)),
        }
    }

    fn flush(&mut self, now_ns: u64, force: bool) -> Vec<FrameOutput> {
        let mut out = Vec::new();
        while let Some((t_ns, _, c)) = self.pending.front() {
            let t_ns = *t_ns;
            let fix = match c {
                Err(e) => Err(FrameError::Vision(e.clone())),
                Ok(c) => match self.angle_at(t_ns, now_ns, force) {
                    None => break,
                    Some(Err(e)) => Err(e),
                    Some(Ok(a))
                        if a.goto || (a.rate * 1e9).to_degrees().abs() > Self::MAX_PLATFORM_DPS =>
                    {
                        Err(FrameError::PlatformTurning {
                            rate_dps: (a.rate * 1e9).to_degrees(),
                        })
                    }
                    Some(Ok(Angle {
                        rad: platform_rad, ..
                    })) => {
                        let centre =
                            self.target_centres_m
                                .get(c.target)
                                .copied()
                                .unwrap_or_else(|| {
                                    self.targets
                                        .get(c.target)
                                        .map_or_else(Vector2::zeros, |t| t.centre_m.xy())
                                });
                        let s = &c.correspondence;
                        let (pose, cov) = rotation_centre_pose(
                            &s.solution,
                            platform_rad,
                            self.platform_sd_rad,
                            &self.calibration,
                            &centre,
                        );
                        Ok(Fix {
                            pose,
                            cov,
                            leds_used: s.pairs.len(),
                            rms_px: s.solution.rms_px,
                            method: s.method,
                            platform_rad,
                            target_id: self.targets.id(c.target),
                        })
                    }
                },
            };
            if let Some((t_ns, blobs, _)) = self.pending.pop_front() {
                out.push(FrameOutput { t_ns, blobs, fix });
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::target::Target;

    /// A frame with a round spot at each LED the camera sees from `pose`.
    fn spots(camera: &Camera, target: &Target, pose: &Pose) -> Vec<u8> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut img = vec![0u8; w * h];
        for l in &target.leds {
            let Some(c) = camera.project(&pose.to_camera(&l.position_m)) else {
                continue;
            };
            let (cx, cy) = (c[0].round() as i64, c[1].round() as i64);
            for y in cy - 6..=cy + 6 {
                for x in cx - 6..=cx + 6 {
                    if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
                        continue;
                    }
                    let r2 = (x as f64 - c[0]).powi(2) + (y as f64 - c[1]).powi(2);
                    let v = 220.0 * (-r2 / 8.0).exp();
                    let p = &mut img[y as usize * w + x as usize];
                    *p = (*p).max(v as u8);
                }
            }
        }
        img
    }

    /// The camera 6 m in front of `target`, `y_m` to the side, facing it.
    fn facing(target: &Target, y_m: f64) -> Pose {
        Pose::looking(
            Vector3::new(6.0, y_m, target.centre_m[2]),
            std::f64::consts::PI,
            0.0,
            0.0,
        )
    }

    fn core() -> VisionCore {
        VisionCore::new(
            Camera::default(),
            Target::default(),
            Calibration::default(),
            VisionConfig::default(),
            0.01f64.to_radians(),
        )
    }

    #[test]
    fn the_platform_angle_is_interpolated_waited_for_and_carried_on() {
        let mut c = core();
        let ms = 1_000_000u64;
        c.platform(0, 0.1);
        c.platform(100 * ms, 0.2);
        let a = |c: &VisionCore, t: u64, now: u64| {
            c.angle_at(t, now, false)
                .map(|r| r.map(|a| (a.rad, a.rate)))
        };
        let (angle, rate) = a(&c, 40 * ms, 100 * ms).unwrap().unwrap();
        assert!((angle - 0.14).abs() < 1e-12);
        // 0.1 rad in 100 ms.
        assert!((rate * 1e9 - 1.0).abs() < 1e-9, "{rate}");
        // After the newest reading: wait, then carry the turn on, at its rate.
        assert_eq!(a(&c, 150 * ms, 160 * ms), None);
        let (carried, rate) = a(&c, 150 * ms, 300 * ms).unwrap().unwrap();
        assert!((carried - 0.25).abs() < 1e-12, "{carried}");
        assert!((rate * 1e9 - 1.0).abs() < 1e-9, "{rate}");
        // Across the half turn: the short way round.
        let mut w = core();
        w.platform(0, std::f64::consts::PI - 0.01);
        w.platform(100 * ms, -std::f64::consts::PI + 0.01);
        let (mid, rate) = a(&w, 50 * ms, 100 * ms).unwrap().unwrap();
        assert!(wrap(mid - std::f64::consts::PI).abs() < 1e-9, "{mid}");
        assert!((rate * 1e9 - 0.2).abs() < 1e-9, "{rate}");
        // Nothing near the exposure: no angle, said so.
        assert_eq!(
            a(&c, 2_000 * ms, 2_500 * ms),
            Some(Err(FrameError::NoPlatformAngle))
        );
    }

    #[test]
    fn a_frame_exposed_while_the_head_turns_to_another_target_gives_no_pose() {
        // The same view, the head following at 3°/s or turning at a hand-over's 30°/s between
        // the two readings around the exposure.
        let camera = Camera::default();
        let target = Target::default();
        let ms = 1_000_000u64;
        let img = spots(&camera, &target, &facing(&target, 0.0));
        let image = Image::new(camera.width as usize, camera.height as usize, &img).unwrap();
        for dps in [3.0, 9.5, 14.0, 16.0, 30.0, -30.0] {
            let mut c = core();
            c.platform(0, 0.3);
            let mut outs = c.frame(50 * ms, &image);
            outs.extend(c.platform(100 * ms, 0.3 + (dps * 0.1f64).to_radians()));
            assert_eq!(outs.len(), 1);
            match &outs[0].fix {
                Ok(_) => assert!(dps.abs() <= VisionCore::MAX_PLATFORM_DPS, "{dps}°/s"),
                Err(FrameError::PlatformTurning { rate_dps }) => {
                    assert!(dps.abs() > VisionCore::MAX_PLATFORM_DPS, "{dps}°/s");
                    assert!((rate_dps - dps).abs() < 1e-6, "{rate_dps}");
                }
                Err(e) => panic!("{dps}°/s: {e}"),
            }
        }
        // A turn that starts between two readings (70 ms after the first, at 30°/s: 0.9° by
        // the second, 9°/s on average; the frame 80 ms after the first): the second reading says the head is on its way to an
        // angle 20° off, and the frame gives no pose; the same frame with the head at rest
        // and sent nowhere gives one. So does a turn that ends between two readings (2.1° to
        // go at the first). Each reading is (angle, the angle it was sent to), after one
        // 100 ms before at `before`.
        let turn = |before: f64, first: (f64, f64), second: (f64, f64)| {
            let mut c = core();
            c.platform_toward(0, before.to_radians(), first.1.to_radians());
            let mut outs = c.platform_toward(100 * ms, first.0.to_radians(), first.1.to_radians());
            outs.extend(c.frame(180 * ms, &image));
            outs.extend(c.platform_toward(200 * ms, second.0.to_radians(), second.1.to_radians()));
            outs.remove(0).fix
        };
        assert!(matches!(
            turn(17.0, (17.0, 17.0), (17.9, 37.0)),
            Err(FrameError::PlatformTurning { .. })
        ));
        assert!(matches!(
            turn(31.9, (34.9, 37.0), (37.0, 37.0)),
            Err(FrameError::PlatformTurning { .. })
        ));
        // Following by speed (sent nowhere: the angle itself), by a small move (1° ahead), or
        // stopped 3° short of where it was sent (a mechanical stop): poses.
        assert!(turn(16.7, (17.0, 17.0), (17.3, 17.3)).is_ok());
        assert!(turn(16.8, (17.0, 18.0), (17.4, 18.0)).is_ok());
        assert!(turn(17.0, (17.0, 20.0), (17.0, 20.0)).is_ok());
    }

    #[test]
    fn frames_wait_for_the_platform_then_track() {
        let camera = Camera::default();
        let target = Target::default();
        let mut c = core();
        let ms = 1_000_000u64;
        c.platform(0, 0.3);
        let mut outs = Vec::new();
        // The camera 6 m in front of the target, moving 2 mm a frame; frames every 40 ms.
        for k in 0..4u64 {
            let pose = facing(&target, 0.002 * k as f64);
            let img = spots(&camera, &target, &pose);
            let image = Image::new(camera.width as usize, camera.height as usize, &img).unwrap();
            let t = 20 * ms + 40 * ms * k;
            outs.extend(c.frame(t, &image));
            if k == 1 {
                // No reading after the first two exposures yet: both wait.
                assert!(outs.is_empty());
                outs.extend(c.platform(100 * ms, 0.3));
                assert_eq!(outs.len(), 2);
            }
        }
        outs.extend(c.finish());
        assert_eq!(outs.len(), 4);
        for (k, o) in outs.iter().enumerate() {
            let fix = o.fix.as_ref().unwrap();
            assert_eq!(fix.leds_used, 16);
            // The camera centre is the rotation centre here: 6 m out, 2 mm a frame.
            assert!((fix.pose[0] - 6.0).abs() < 2e-3, "{k}: {}", fix.pose);
            assert!(
                (fix.pose[1] - 0.002 * k as f64).abs() < 1e-3,
                "{k}: {}",
                fix.pose
            );
            assert!((fix.platform_rad - 0.3).abs() < 1e-12);
            // The first frame is searched whole, the others tracked.
            assert_eq!(
                fix.method == Method::Tracking,
                k > 0,
                "{k}: {:?}",
                fix.method
            );
        }
        // A dark frame gives no pose, says why, and the next frame is searched whole.
        let dark = vec![0u8; (camera.width * camera.height) as usize];
        let image = Image::new(camera.width as usize, camera.height as usize, &dark).unwrap();
        // (It needs no platform angle: it is out at once.)
        let o = c.frame(500 * ms, &image);
        assert_eq!(o.len(), 1);
        assert!(matches!(
            o[0].fix,
            Err(FrameError::Vision(
                crate::vision::VisionError::TooFewBlobs { .. }
            ))
        ));
        assert!(c.last.is_none());
    }

    #[test]
    fn when_the_tracked_target_is_hidden_the_other_in_view_is_tracked_and_named() {
        // Two designed boards 2 m apart facing +x; the camera 6 m out between them (both in the
        // frame), moving 2 mm a frame. After three frames the first board is hidden.
        let camera = Camera::default();
        let a = crate::distinguish::irregular("A", 1, Vector3::zeros());
        let b = crate::distinguish::irregular("B", 5, Vector3::new(0.0, 2.0, 0.0));
        let set = TargetSet::new(vec![(7, a.clone()), (9, b.clone())]).unwrap();
        let mut c = VisionCore::new(
            camera,
            set,
            Calibration::default(),
            VisionConfig::default(),
            0.01f64.to_radians(),
        );
        let ms = 1_000_000u64;
        c.platform(0, 0.0);
        let mut outs = Vec::new();
        for k in 0..6u64 {
            let y = 1.0 + 0.002 * k as f64;
            let pose = Pose::looking(Vector3::new(6.0, y, 0.0), std::f64::consts::PI, 0.0, 0.0);
            let ib = spots(&camera, &b, &pose);
            let img: Vec<u8> = if k < 3 {
                let ia = spots(&camera, &a, &pose);
                ia.iter().zip(&ib).map(|(p, q)| *p.max(q)).collect()
            } else {
                ib
            };
            let image = Image::new(camera.width as usize, camera.height as usize, &img).unwrap();
            outs.extend(c.frame(20 * ms + 40 * ms * k, &image));
        }
        outs.extend(c.finish());
        let fixes: Vec<&Fix> = outs.iter().map(|o| o.fix.as_ref().unwrap()).collect();
        let seen: Vec<(u32, Method)> = fixes.iter().map(|f| (f.target_id, f.method)).collect();
        // The first frame searched (A: first in the set, all its LEDs matched), then tracked on
        // A while it verifies; once A is hidden, tracked on B at once, without a search.
        use Method::{Search, Tracking};
        assert_eq!(
            seen,
            vec![
                (7, Search),
                (7, Tracking),
                (7, Tracking),
                (9, Tracking),
                (9, Tracking),
                (9, Tracking)
            ]
        );
        for (k, f) in fixes.iter().enumerate() {
            assert!(
                (f.pose[1] - (1.0 + 0.002 * k as f64)).abs() < 1e-3,
                "{k}: {}",
                f.pose
            );
            assert_eq!(f.leds_used, 16, "{k}");
        }
    }

    #[test]
    fn a_sensor_window_gives_what_the_full_frame_gives() {
        let camera = Camera::default();
        let target = Target::default();
        let (w, h) = (camera.width as usize, camera.height as usize);
        let ms = 1_000_000u64;
        let (mut full, mut windowed) = (core(), core());
        for c in [&mut full, &mut windowed] {
            c.platform(0, 0.0);
        }
        for k in 0..3u64 {
            let pose = facing(&target, 0.01 * k as f64);
            let img = spots(&camera, &target, &pose);
            // The window: the LEDs' bounding box with a margin.
            let px: Vec<Vector2<f64>> = target
                .leds
                .iter()
                .filter_map(|l| camera.project(&pose.to_camera(&l.position_m)))
                .collect();
            let x0 = px.iter().map(|p| p[0]).fold(f64::MAX, f64::min) as usize - 40;
            let y0 = px.iter().map(|p| p[1]).fold(f64::MAX, f64::min) as usize - 40;
            let x1 = px.iter().map(|p| p[0]).fold(f64::MIN, f64::max) as usize + 40;
            let y1 = px.iter().map(|p| p[1]).fold(f64::MIN, f64::max) as usize + 40;
            let (ww, wh) = (x1 - x0, y1 - y0);
            let crop: Vec<u8> = (y0..y1)
                .flat_map(|y| img[y * w + x0..y * w + x1].iter().copied())
                .collect();
            let t = 20 * ms + 40 * ms * k;
            let mut a = full.frame(t, &Image::new(w, h, &img).unwrap());
            let mut b = windowed.frame_in_window(t, &Image::new(ww, wh, &crop).unwrap(), [x0, y0]);
            a.extend(full.platform(t + 10 * ms, 0.0));
            b.extend(windowed.platform(t + 10 * ms, 0.0));
            assert_eq!(a.len(), 1);
            assert_eq!(b.len(), 1);
            let (fa, fb) = (a[0].fix.as_ref().unwrap(), b[0].fix.as_ref().unwrap());
            assert_eq!(fa.method, fb.method, "frame {k}");
            assert!(
                (fa.pose - fb.pose).norm() < 1e-9,
                "frame {k}: {} vs {}",
                fa.pose,
                fb.pose
            );
            assert_eq!(fa.leds_used, fb.leds_used);
            for (ba, bb) in a[0].blobs.iter().zip(&b[0].blobs) {
                assert!((ba.centre - bb.centre).norm() < 1e-9);
            }
        }
    }
}

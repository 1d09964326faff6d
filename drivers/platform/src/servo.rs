//! Servo tracking of the LED target (docs/design.md §3.13, the paper's Fig. 3–4): sweep to find the
//! target; once found, keep its centre in the middle of the image, leading the AGV's own
//! rotation; never command beyond the platform's soft limits.
//!
//! Angles: the platform's pan is counter-clockwise seen from above; the image's u grows to the
//! right, so a target right of the centre (u > cx) needs a smaller pan angle.

/// Settings of the servo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoConfig {
    /// Camera focal length, pixels.
    pub fx_px: f64,
    /// Principal point column, pixels.
    pub cx_px: f64,
    /// Soft limits of the platform, degrees.
    pub limits_deg: (f64, f64),
    /// Blobs needed to call the target seen (the pose needs 6).
    pub min_blobs: usize,
    /// Without the target this long, search again, seconds.
    pub lost_after_s: f64,
    /// Head speed of the search sweep, 1..=63.
    pub sweep_speed: i32,
    /// The sweep turns back this far before a limit, degrees.
    pub limit_margin_deg: f64,
    /// How far ahead the AGV's rotation is led, seconds (vision latency + head response).
    pub lookahead_s: f64,
    /// Errors below this are left alone, degrees (no chasing of centroid noise).
    pub deadband_deg: f64,
    /// Errors within this are followed by turning at a speed (the head moves smoothly, so that
    /// the angle between two readings is their interpolation and vision's yaw stays right);
    /// larger ones by an absolute move, degrees. 0: absolute moves only.
    pub turn_band_deg: f64,
    /// The head's pan speed per Pelco-D speed unit, deg/s (its speed at 0x3F over 63).
    pub dps_per_speed: f64,
    /// Time in which a turn takes out the error, s.
    pub settle_s: f64,
    /// After losing the target, hold the direction it was last seen in (turning against the
    /// AGV's rotation) this long before sweeping, s: a target blocked for a while (a worker
    /// walking through the line of sight) reappears where it was, not where a sweep has gone.
    pub hold_lost_s: f64,
}

impl Default for ServoConfig {
    /// The paper's camera (2560 px wide, 37° field of view: fx ≈ 3826 px), a full-turn head.
    fn default() -> Self {
        Self {
            fx_px: 3826.0,
            cx_px: 1280.0,
            limits_deg: (0.0, 359.99),
            min_blobs: 6,
            lost_after_s: 1.0,
            sweep_speed: 20,
            limit_margin_deg: 2.0,
            lookahead_s: 0.3,
            deadband_deg: 0.05,
            turn_band_deg: 2.0,
            dps_per_speed: 30.0 / 63.0,
            settle_s: 0.5,
            hold_lost_s: 10.0,
        }
    }
}

/// What the servo wants the head to do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Move to this angle, degrees.
    Goto(f64),
    /// Turn at this head speed (positive counter-clockwise).
    Turn(i32),
    /// Leave the head where it is.
    Hold,
}

/// What the camera saw of the target in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    /// Mean column of the blobs, pixels.
    pub mean_u_px: f64,
    /// Number of blobs.
    pub blobs: usize,
    /// The head's angle when the frame was exposed, degrees (`None`: unknown, the angle now
    /// is taken). The frame is seen a vision latency after its exposure; a head that moved
    /// since must be corrected from where it was, or it overshoots and hunts.
    pub pan_deg_at_exposure: Option<f64>,
    /// How long ago the frame was exposed, s (0: just now): the AGV has turned on since.
    pub age_s: f64,
}

/// The servo's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Sweeping in this direction (+1 counter-clockwise, −1 clockwise).
    Searching(i32),
    /// Holding the target.
    Tracking,
}

/// The servo controller.
#[derive(Debug, Clone)]
pub struct Servo {
    cfg: ServoConfig,
    mode: Mode,
    last_seen_ns: Option<u64>,
    /// The first update's time: a servo that has not seen the target yet holds its direction
    /// (the head may be parked on the target while the camera starts) for `hold_lost_s`.
    started_ns: Option<u64>,
    last_error_sign: f64,
    /// The speed of the last turn commanded (0: none, or stopped).
    turning: i32,
}

impl Servo {
    /// A servo that first holds the head's direction for `hold_lost_s` (the camera may still be
    /// starting, the head parked on the target), then searches counter-clockwise.
    pub fn new(cfg: ServoConfig) -> Self {
        Self {
            cfg,
            mode: Mode::Tracking,
            last_seen_ns: None,
            started_ns: None,
            last_error_sign: 1.0,
            turning: 0,
        }
    }

    /// Its settings.
    pub fn config(&self) -> &ServoConfig {
        &self.cfg
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Starts a search now (an operator's or the PLC's request).
    pub fn search(&mut self) {
        self.mode = Mode::Searching(if self.last_error_sign < 0.0 { 1 } else { -1 });
        self.last_seen_ns = None;
        self.started_ns = Some(0);
    }

    fn clamp(&self, deg: f64) -> f64 {
        deg.clamp(self.cfg.limits_deg.0, self.cfg.limits_deg.1)
    }

    /// Decides the next action at `now_ns`, with the head at `pan_deg`, the latest sighting
    /// (if the newest frame had one) and the AGV's yaw rate (counter-clockwise, rad/s).
    pub fn update(
        &mut self,
        now_ns: u64,
        pan_deg: f64,
        sighting: Option<Sighting>,
        agv_omega_radps: f64,
    ) -> Action {
        let mut a = self.decide(now_ns, pan_deg, sighting, agv_omega_radps);
        // A head left turning (a hold keeps the last command) is stopped before a limit.
        if a == Action::Hold && self.turning != 0 {
            a = Action::Turn(self.limited(self.turning, pan_deg));
        }
        match a {
            Action::Turn(v) => self.turning = v,
            Action::Goto(_) => self.turning = 0,
            Action::Hold => {}
        }
        a
    }

    /// A turn at `speed` from `pan_deg`, stopped within the limit margin of a limit it heads
    /// for (no overshoot past a limit in the cycles before the next reading).
    fn limited(&self, speed: i32, pan_deg: f64) -> i32 {
        let (min, max) = self.cfg.limits_deg;
        let m = self.cfg.limit_margin_deg;
        if (speed > 0 && pan_deg >= max - m) || (speed < 0 && pan_deg <= min + m) {
            0
        } else {
            speed.clamp(-63, 63)
        }
    }

    /// A turn at `dps` (counter-clockwise positive) in the head's speed units, from `pan_deg`.
    fn turn(&self, dps: f64, pan_deg: f64) -> Action {
        let speed = (dps / self.cfg.dps_per_speed).round().clamp(-63.0, 63.0) as i32;
        Action::Turn(self.limited(speed, pan_deg))
    }

    fn decide(
        &mut self,
        now_ns: u64,
        pan_deg: f64,
        sighting: Option<Sighting>,
        agv_omega_radps: f64,
    ) -> Action {
        self.started_ns.get_or_insert(now_ns);
        let seen = sighting.filter(|s| s.blobs >= self.cfg.min_blobs && s.mean_u_px.is_finite());
        if let Some(s) = seen {
            self.last_seen_ns = Some(now_ns);
            self.mode = Mode::Tracking;
            // Bearing of the target from the optical axis, counter-clockwise positive.
            let bearing_deg = -((s.mean_u_px - self.cfg.cx_px) / self.cfg.fx_px)
                .atan()
                .to_degrees();
            self.last_error_sign = bearing_deg.signum();
            // The platform turns with the AGV: lead the AGV's rotation by turning against it.
            let lead_deg = -agv_omega_radps.to_degrees() * self.cfg.lookahead_s;
            let base = s
                .pan_deg_at_exposure
                .filter(|p| p.is_finite())
                .unwrap_or(pan_deg);
            let desired = self.clamp(base + bearing_deg + lead_deg);
            // Where the target is now, without the lead: the AGV has turned on since the
            // exposure; a turn follows its rotation by turning against it.
            let since = -agv_omega_radps.to_degrees() * s.age_s.clamp(0.0, 1.0);
            let error = self.clamp(base + bearing_deg + since) - pan_deg;
            if self.cfg.turn_band_deg > 0.0
                && error.abs() <= self.cfg.turn_band_deg
                && self.cfg.dps_per_speed > 0.0
            {
                let follow = -agv_omega_radps.to_degrees();
                let correct = if error.abs() < self.cfg.deadband_deg {
                    0.0
                } else {
                    error / self.cfg.settle_s.max(0.05)
                };
                return self.turn(follow + correct, pan_deg);
            }
            if (desired - pan_deg).abs() < self.cfg.deadband_deg {
                return Action::Hold;
            }
            return Action::Goto(desired);
        }
        if self.mode == Mode::Tracking {
            let lost = self
                .last_seen_ns
                .is_none_or(|t| now_ns.saturating_sub(t) as f64 * 1e-9 > self.cfg.lost_after_s);
            if !lost {
                return Action::Hold;
            }
            let held = self
                .last_seen_ns
                .or(self.started_ns)
                .is_some_and(|t| now_ns.saturating_sub(t) as f64 * 1e-9 <= self.cfg.hold_lost_s);
            if held && self.cfg.dps_per_speed > 0.0 {
                // The direction it was seen in, held against the AGV's rotation.
                return self.turn(-agv_omega_radps.to_degrees(), pan_deg);
            }
            // Search towards where the target was last seen going.
            self.mode = Mode::Searching(if self.last_error_sign >= 0.0 { 1 } else { -1 });
        }
        let Mode::Searching(mut dir) = self.mode else {
            return Action::Hold;
        };
        let (min, max) = self.cfg.limits_deg;
        if pan_deg >= max - self.cfg.limit_margin_deg {
            dir = -1;
        } else if pan_deg <= min + self.cfg.limit_margin_deg {
            dir = 1;
        }
        self.mode = Mode::Searching(dir);
        Action::Turn(dir * self.cfg.sweep_speed.clamp(1, 63))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sighting(u: f64) -> Option<Sighting> {
        Some(Sighting {
            mean_u_px: u,
            blobs: 16,
            pan_deg_at_exposure: None,
            age_s: 0.0,
        })
    }

    /// The servo following by absolute moves only (no turning at a speed).
    fn absolute_moves() -> ServoConfig {
        ServoConfig {
            turn_band_deg: 0.0,
            ..ServoConfig::default()
        }
    }

    #[test]
    fn a_target_right_of_centre_turns_the_platform_right_by_its_bearing() {
        let cfg = absolute_moves();
        let mut s = Servo::new(cfg);
        let du = 200.0;
        let a = s.update(0, 90.0, sighting(cfg.cx_px + du), 0.0);
        let expected = 90.0 - (du / cfg.fx_px).atan().to_degrees();
        assert_eq!(a, Action::Goto(expected));
        assert_eq!(s.mode(), Mode::Tracking);
        assert_eq!(
            s.update(1, 90.0, sighting(cfg.cx_px + 1.0), 0.0),
            Action::Hold,
            "inside the deadband"
        );
    }

    #[test]
    fn the_agv_rotation_is_led() {
        let cfg = absolute_moves();
        let mut s = Servo::new(cfg);
        // The AGV turns left at 5°/s: the platform must turn right to hold the target.
        let a = s.update(0, 90.0, sighting(cfg.cx_px), 5f64.to_radians());
        assert_eq!(a, Action::Goto(90.0 - 5.0 * cfg.lookahead_s));
    }

    #[test]
    fn never_beyond_the_limits() {
        let cfg = ServoConfig {
            limits_deg: (30.0, 150.0),
            turn_band_deg: 0.0,
            ..Default::default()
        };
        let mut s = Servo::new(cfg);
        assert_eq!(s.update(0, 149.0, sighting(0.0), 0.0), Action::Goto(150.0));
        assert_eq!(s.update(1, 31.0, sighting(2559.0), 0.0), Action::Goto(30.0));
    }

    #[test]
    fn losing_the_target_starts_a_sweep_that_turns_back_at_the_limits() {
        let cfg = ServoConfig {
            limits_deg: (30.0, 150.0),
            turn_band_deg: 0.0,
            hold_lost_s: 0.0,
            ..Default::default()
        };
        let mut s = Servo::new(cfg);
        s.update(0, 90.0, sighting(cfg.cx_px - 100.0), 0.0); // seen to the left
        assert_eq!(
            s.update(500_000_000, 90.0, None, 0.0),
            Action::Hold,
            "briefly unseen"
        );
        assert_eq!(
            s.update(1_500_000_000, 90.0, None, 0.0),
            Action::Turn(20),
            "lost: search left"
        );
        assert_eq!(
            s.update(1_600_000_000, 148.5, None, 0.0),
            Action::Turn(-20),
            "turn back before the limit"
        );
        assert_eq!(s.update(1_700_000_000, 100.0, None, 0.0), Action::Turn(-20));
        assert_eq!(s.update(1_800_000_000, 31.0, None, 0.0), Action::Turn(20));
        let few = Some(Sighting {
            mean_u_px: 1280.0,
            blobs: 3,
            pan_deg_at_exposure: None,
            age_s: 0.0,
        });
        assert_eq!(
            s.update(1_900_000_000, 60.0, few, 0.0),
            Action::Turn(20),
            "3 blobs are not the target"
        );
    }

    /// A frame seen a latency after its exposure, the head moved since: the servo corrects from
    /// where the head was at the exposure, so it goes to the target, not past it (the whole
    /// hall found the head hunting around the target when the angle now was taken).
    #[test]
    fn a_late_frame_is_corrected_from_the_heads_angle_at_its_exposure() {
        let cfg = absolute_moves();
        let mut s = Servo::new(cfg);
        // The target is 1° left of where the head pointed at the exposure (100°); the head has
        // since moved to 100.8° towards it.
        let du = -(1f64.to_radians().tan()) * cfg.fx_px;
        let seen = Sighting {
            mean_u_px: cfg.cx_px + du,
            blobs: 16,
            pan_deg_at_exposure: Some(100.0),
            age_s: 0.1,
        };
        match s.update(0, 100.8, Some(seen), 0.0) {
            Action::Goto(d) => assert!((d - 101.0).abs() < 1e-9, "{d}"),
            a => panic!("{a:?}"),
        }
        // Without the exposure's angle, the same frame sends it 1° past where it is now.
        let now_only = Sighting {
            pan_deg_at_exposure: None,
            ..seen
        };
        match s.update(1, 100.8, Some(now_only), 0.0) {
            Action::Goto(d) => assert!((d - 101.8).abs() < 1e-9, "{d}"),
            a => panic!("{a:?}"),
        }
    }

    /// Small errors are followed by turning: at the AGV's rotation, against it, plus the error
    /// over the settling time, in the head's speed units; large ones by an absolute move; never
    /// into a limit.
    #[test]
    fn small_errors_are_followed_by_turning_and_large_ones_by_a_move() {
        let cfg = ServoConfig::default();
        let mut s = Servo::new(cfg);
        let at = |deg: f64| Sighting {
            mean_u_px: cfg.cx_px - cfg.fx_px * deg.to_radians().tan(),
            blobs: 16,
            pan_deg_at_exposure: Some(180.0),
            age_s: 0.0,
        };
        // Centred, the AGV turning left at 3°/s: the head turns right at 3°/s (6.3 units).
        assert_eq!(
            s.update(0, 180.0, Some(at(0.0)), 3f64.to_radians()),
            Action::Turn(-6)
        );
        // 0.5° left of the axis, the AGV still: 1°/s left (2.1 units).
        assert_eq!(s.update(1, 180.0, Some(at(0.5)), 0.0), Action::Turn(2));
        // Inside the deadband, still: stop.
        assert_eq!(s.update(2, 180.0, Some(at(0.01)), 0.0), Action::Turn(0));
        // 5° off: an absolute move.
        match s.update(3, 180.0, Some(at(5.0)), 0.0) {
            Action::Goto(d) => assert!((d - 185.0).abs() < 1e-9, "{d}"),
            a => panic!("{a:?}"),
        }
        // Within the margin of the upper limit, a turn further up is not made (the target is
        // 1° up, inside the limits).
        let top = Sighting {
            pan_deg_at_exposure: Some(358.5),
            ..at(1.0)
        };
        assert_eq!(s.update(4, 358.5, Some(top), 0.0), Action::Turn(0));
        // A turn left running by a hold is stopped there too.
        assert_eq!(s.update(5, 180.0, Some(at(0.5)), 0.0), Action::Turn(2));
        assert_eq!(s.update(6, 358.5, None, 0.0), Action::Turn(0));
        // The AGV's rotation since a late frame's exposure is taken into account: centred 0.2 s
        // ago while the AGV turns left at 5°/s, the target is now 1° right.
        let late = Sighting {
            age_s: 0.2,
            ..at(0.0)
        };
        // 5°/s to follow plus 1° over 0.5 s, right: −7°/s, −14.7 units.
        assert_eq!(
            s.update(7, 180.0, Some(late), 5f64.to_radians()),
            Action::Turn(-15)
        );
    }

    /// A target lost from view is first held where it was seen (against the AGV's rotation),
    /// then searched for by sweeping once the hold is over.
    #[test]
    fn a_lost_target_is_held_then_searched_for() {
        let cfg = ServoConfig::default();
        let mut s = Servo::new(cfg);
        // Last seen a little left of the axis: the search goes left.
        let seen = Sighting {
            mean_u_px: cfg.cx_px - 5.0,
            blobs: 16,
            pan_deg_at_exposure: Some(180.0),
            age_s: 0.0,
        };
        s.update(0, 180.0, Some(seen), 0.0);
        let sec = 1_000_000_000u64;
        // Within a second: nothing changes.
        assert_eq!(s.update(sec / 2, 180.0, None, 0.0), Action::Hold);
        // Lost, the AGV turning left at 3°/s: the head turns right at 3°/s to hold the direction.
        assert_eq!(
            s.update(2 * sec, 180.0, None, 3f64.to_radians()),
            Action::Turn(-6)
        );
        assert_eq!(s.mode(), Mode::Tracking);
        // After the hold, the sweep.
        assert!(matches!(
            s.update(11 * sec, 170.0, None, 0.0),
            Action::Turn(20 | -20)
        ));
        assert!(matches!(s.mode(), Mode::Searching(_)));
    }

    /// Closed loop against a simple plant: a world-fixed target, an AGV rotating in place, a
    /// head that reaches its commanded angle within the 0.1 s cycle, observations without
    /// latency. With the lead set to the plant's delay (one cycle) the target stays centred;
    /// with the default lead (0.3 s, for a real camera's latency) it is over-led by exactly
    /// the difference.
    #[test]
    fn closed_loop_holds_a_fixed_target_while_the_agv_rotates() {
        assert!(closed_loop_worst_deg(0.1) < 1e-9);
        let over = closed_loop_worst_deg(0.3);
        assert!(
            (over - 3.0 * 0.2).abs() < 1e-9,
            "over-led by 3°/s × 0.2 s, got {over}"
        );
    }

    fn closed_loop_worst_deg(lookahead_s: f64) -> f64 {
        let cfg = ServoConfig {
            lookahead_s,
            deadband_deg: 0.0,
            turn_band_deg: 0.0,
            ..Default::default()
        };
        let mut s = Servo::new(cfg);
        let target_world_deg = 70.0;
        let omega = 3f64.to_radians();
        let mut pan = target_world_deg; // starts on target
        let mut worst = 0.0f64;
        for k in 0..200u64 {
            let t = k as f64 * 0.1;
            let yaw_deg = (omega * t).to_degrees();
            let bearing = target_world_deg - yaw_deg - pan; // in the camera, CCW
            let u = cfg.cx_px - cfg.fx_px * bearing.to_radians().tan();
            if k > 5 {
                worst = worst.max(bearing.abs());
            }
            if let Action::Goto(d) = s.update(k * 100_000_000, pan, sighting(u), omega) {
                pan = d;
            }
        }
        worst
    }
}

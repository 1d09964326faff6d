//! Which target a camera's platform should look at (docs/targets.md, "Hand-over").
//!
//! One target covers a camera only while it is 3.5–10 m away and within the view angle of the
//! target's normal. Along a long path the platform has to turn from one target to the next
//! before the first one leaves that band, while the AGV is still covered, so that the fusion
//! dead-reckons only for the turn itself. The rule, a pure function of where the camera will
//! be:
//!
//! 1. For every target, predict how long the camera stays in view of it from now on
//!    (continuously, in steps of [`HandoverConfig::step_s`] up to
//!    [`HandoverConfig::horizon_s`]), along the motion the AGV has now (its pose and body
//!    twist, held constant).
//! 2. Keep the current target while it is in view for longer than
//!    [`HandoverConfig::lead_s`] (no switching back and forth where two overlap).
//! 3. Otherwise take the target in view for the longest; among those that last the whole
//!    horizon, the one vision measures best now (the paper's Eq. 11 error at its distance and
//!    view angle). A switch costs a blind turn, so it is made only to a target that lasts
//!    `lead_s` longer than the current one; the current one is kept otherwise, until it
//!    leaves the view.
//!
//! `lead_s` must cover the platform's turn and the first fix after it: at 30°/s a 90° turn
//! takes 3 s.

use crate::kinematics::Twist;
use crate::motion::propagate;
use crate::mounting::Mounting;
use crate::sr_cdkf::wrap;
use nalgebra::{Vector2, Vector3};

/// Where a target is in the world, as the platform needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// The target's id (its `targets.toml` id).
    pub id: u16,
    /// Its centre, world, m.
    pub centre_m: Vector2<f64>,
    /// The direction its normal points to (towards where it can be seen from), rad.
    pub normal_rad: f64,
}

impl Placement {
    /// How the camera at `camera_m` (world, m) sees this target: its distance, m, and the
    /// angle off the target's normal, rad.
    pub fn view(&self, camera_m: &Vector2<f64>) -> (f64, f64) {
        let los = camera_m - self.centre_m;
        let alpha = wrap(los[1].atan2(los[0]) - self.normal_rad);
        (los.norm(), alpha)
    }

    /// The platform's angle (from the AGV's axis, counter-clockwise, rad) that points a camera
    /// at `camera_m` on an AGV heading `yaw_rad` at this target.
    pub fn bearing_rad(&self, camera_m: &Vector2<f64>, yaw_rad: f64) -> f64 {
        let d = self.centre_m - camera_m;
        wrap(d[1].atan2(d[0]) - yaw_rad)
    }
}

/// Settings of the choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandoverConfig {
    /// Camera–target distances vision works over, m (docs/design.md: 3.5–10 m).
    pub range_m: (f64, f64),
    /// Largest view angle off a target's normal, rad.
    pub max_view_rad: f64,
    /// How far ahead the camera's path is predicted, s.
    pub horizon_s: f64,
    /// The prediction's step, s.
    pub step_s: f64,
    /// The current target is kept while it stays in view longer than this, s: the time the
    /// platform needs to turn to another and find it, with a margin.
    pub lead_s: f64,
    /// With two cameras, while the other one sees nothing (turning, blocked), a switch waits
    /// until the current target has less than this left, s ([`choose_giving_way`]).
    pub give_way_s: f64,
}

impl Default for HandoverConfig {
    fn default() -> Self {
        Self {
            range_m: (3.5, 10.0),
            max_view_rad: 45f64.to_radians(),
            horizon_s: 20.0,
            step_s: 0.25,
            lead_s: 5.0,
            give_way_s: 1.0,
        }
    }
}

impl HandoverConfig {
    /// These settings with every value made usable: a step of 0.01–10 s (0.25 s if it is not
    /// finite), a horizon of 0–600 s (20 s), a lead of 0 to the horizon (5 s).
    pub fn sane(&self) -> Self {
        let d = Self::default();
        let or = |v: f64, default: f64| if v.is_finite() { v } else { default };
        let horizon_s = or(self.horizon_s, d.horizon_s).clamp(0.0, 600.0);
        Self {
            range_m: self.range_m,
            max_view_rad: self.max_view_rad,
            horizon_s,
            step_s: or(self.step_s, d.step_s).clamp(0.01, 10.0),
            lead_s: or(self.lead_s, d.lead_s).clamp(0.0, horizon_s),
            give_way_s: or(self.give_way_s, d.give_way_s).clamp(0.0, horizon_s),
        }
    }

    /// Whether a camera at `camera_m` can see `target`.
    pub fn in_view(&self, target: &Placement, camera_m: &Vector2<f64>) -> bool {
        let (d, alpha) = target.view(camera_m);
        d >= self.range_m.0 && d <= self.range_m.1 && alpha.abs() <= self.max_view_rad
    }
}

/// Where a camera mounted `rotation_centre_body_m` from the control centre will be, every
/// [`HandoverConfig::step_s`] from now up to [`HandoverConfig::horizon_s`], if the AGV at
/// `pose` keeps its body `twist` (the first point is where it is now).
pub fn camera_path(
    config: &HandoverConfig,
    pose: &Vector3<f64>,
    twist: &Twist,
    rotation_centre_body_m: &Vector2<f64>,
) -> Vec<Vector2<f64>> {
    let config = config.sane();
    let step = config.step_s;
    let n = (config.horizon_s / step).floor() as usize;
    let mut p = *pose;
    let mut out = Vec::with_capacity(n + 1);
    for k in 0..=n {
        if k > 0 {
            p = propagate(&p, twist, step, &Vector3::zeros());
        }
        out.push(camera_at(&p, rotation_centre_body_m));
    }
    out
}

/// Where the camera's rotation centre is, world xy, with the control centre at `pose`.
fn camera_at(pose: &Vector3<f64>, rotation_centre_body_m: &Vector2<f64>) -> Vector2<f64> {
    Mounting {
        rotation_centre_body_m: *rotation_centre_body_m,
    }
    .to_rotation_centre(pose)
    .xy()
}

/// How long (s, a multiple of `step_s`) a camera along `path` (see [`camera_path`]) stays in
/// view of `target`; 0 if it is not in view now.
pub fn time_in_view(config: &HandoverConfig, target: &Placement, path: &[Vector2<f64>]) -> f64 {
    let inside = path
        .iter()
        .take_while(|c| config.in_view(target, c))
        .count();
    inside.saturating_sub(1) as f64 * config.sane().step_s
}

/// [`choose`] for one of two cameras: while the other camera sees nothing (`other_blind`:
/// its platform turning, its view blocked), a turn away from a target still in view for more
/// than [`HandoverConfig::give_way_s`] waits, so that both are not blind at once.
pub fn choose_giving_way(
    config: &HandoverConfig,
    targets: &[Placement],
    current: Option<u16>,
    path: &[Vector2<f64>],
    other_blind: bool,
) -> Option<u16> {
    let chosen = choose(config, targets, current, path);
    if other_blind {
        held_back(config, targets, current, path, chosen)
    } else {
        chosen
    }
}

/// The giving-way step of [`choose_giving_way`] on a choice already made (`chosen`, by
/// [`choose`]): the current target, while it stays in view for more than
/// [`HandoverConfig::give_way_s`], or `chosen`.
pub fn held_back(
    config: &HandoverConfig,
    targets: &[Placement],
    current: Option<u16>,
    path: &[Vector2<f64>],
    chosen: Option<u16>,
) -> Option<u16> {
    if chosen == current {
        return chosen;
    }
    let config = config.sane();
    let lasting = current
        .and_then(|id| targets.iter().find(|t| t.id == id))
        .map_or(0.0, |t| time_in_view(&config, t, path));
    if lasting > config.give_way_s {
        current
    } else {
        chosen
    }
}

/// What a placement of targets gives one camera along a known path ([`coverage`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Coverage {
    /// Time along the path with the target looked at in view, s.
    pub covered_s: f64,
    /// The path's time, s.
    pub path_s: f64,
    /// The stretches without a target in view: (from, to), s from the path's start.
    pub gaps: Vec<(f64, f64)>,
    /// Each change of target.
    pub handovers: Vec<CoverageHandover>,
}

/// A change of target along a path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoverageHandover {
    /// When, s from the path's start.
    pub t_s: f64,
    /// The target it looked at.
    pub from: Option<u16>,
    /// The one it turns to.
    pub to: Option<u16>,
    /// How long the target it leaves was still in view then, s: the room the platform has to
    /// turn later (0 for a switch forced by losing it).
    pub overlap_s: f64,
}

/// The pose on `path` (`(t_s, [x, y, θ])`, in time order) at `t_s`: interpolated between the
/// rows around it (yaw the short way round), the first or last row outside them. `from` is
/// where the search starts (times asked for in order).
fn pose_at(path: &[(f64, Vector3<f64>)], t_s: f64, from: &mut usize) -> Vector3<f64> {
    while *from + 1 < path.len() && path[*from + 1].0 <= t_s {
        *from += 1;
    }
    let (ta, a) = path[*from];
    let Some(&(tb, b)) = path.get(*from + 1) else {
        return a;
    };
    if tb <= ta || t_s <= ta {
        return a;
    }
    let f = ((t_s - ta) / (tb - ta)).clamp(0.0, 1.0);
    Vector3::new(
        a[0] + (b[0] - a[0]) * f,
        a[1] + (b[1] - a[1]) * f,
        wrap(a[2] + wrap(b[2] - a[2]) * f),
    )
}

/// Runs the rule along `path` (`(t_s, [x, y, θ])` of the control centre, in time order;
/// interpolated between rows) for a camera turning about `rotation_centre_body_m`: which
/// target it looks at along the way, the hand-overs, and where it has none in view. The
/// prediction is the path itself (the route is known when the placement is planned), sampled
/// every [`HandoverConfig::step_s`] from the first row to the last, both included; turning
/// takes no time here.
pub fn coverage(
    config: &HandoverConfig,
    targets: &[Placement],
    path: &[(f64, Vector3<f64>)],
    rotation_centre_body_m: &Vector2<f64>,
) -> Coverage {
    let config = config.sane();
    let (Some(first), Some(last)) = (path.first(), path.last()) else {
        return Coverage::default();
    };
    let (t0, t1) = (first.0, last.0.max(first.0));
    let step = config.step_s;
    // Samples every step, and the last row's time.
    let n = ((t1 - t0) / step).ceil().clamp(0.0, 1e6) as usize;
    let times: Vec<f64> = (0..=n).map(|i| (t0 + i as f64 * step).min(t1)).collect();
    let mut k = 0;
    let cams: Vec<Vector2<f64>> = times
        .iter()
        .map(|&t| camera_at(&pose_at(path, t, &mut k), rotation_centre_body_m))
        .collect();
    // For every target, how many samples from each one on it stays in view (one pass back).
    let runs: Vec<Vec<u32>> = targets
        .iter()
        .map(|t| {
            let mut run = vec![0u32; cams.len() + 1];
            for i in (0..cams.len()).rev() {
                run[i] = if config.in_view(t, &cams[i]) {
                    run[i + 1] + 1
                } else {
                    0
                };
            }
            run
        })
        .collect();
    let ahead = (config.horizon_s / step).floor() as usize;
    let mut out = Coverage {
        path_s: t1 - t0,
        ..Coverage::default()
    };
    let mut current: Option<u16> = None;
    let mut gap_from: Option<f64> = None;
    for i in 0..cams.len() {
        let t = times[i] - t0;
        // As `time_in_view` over the next `ahead` samples.
        let lasting: Vec<(f64, bool)> = runs
            .iter()
            .map(|r| {
                let inside = (r[i] as usize).min(ahead + 1).min(cams.len() - i);
                (inside.saturating_sub(1) as f64 * step, r[i] > 0)
            })
            .collect();
        let horizon = ahead.min(cams.len() - 1 - i) as f64 * step;
        let chosen = decide(&config, targets, current, &lasting, horizon, &cams[i]);
        if chosen != current {
            let overlap_s = current
                .and_then(|id| targets.iter().position(|p| p.id == id))
                .map_or(0.0, |k| lasting[k].0);
            out.handovers.push(CoverageHandover {
                t_s: t,
                from: current,
                to: chosen,
                overlap_s,
            });
            current = chosen;
        }
        let seen = current
            .and_then(|id| targets.iter().position(|p| p.id == id))
            .is_some_and(|k| lasting[k].1);
        // Each sample stands for the time to the next one (the last for none).
        let dt = times.get(i + 1).map_or(0.0, |next| next - times[i]);
        if seen {
            out.covered_s += dt;
        }
        match (seen, gap_from) {
            (false, None) => gap_from = Some(t),
            (true, Some(a)) => {
                out.gaps.push((a, t));
                gap_from = None;
            }
            _ => {}
        }
    }
    if let Some(a) = gap_from {
        out.gaps.push((a, out.path_s));
    }
    out
}

/// Where a platform's head must point to look at `target` from an AGV at `pose` (the control
/// centre `[x, y, θ]`) whose camera turns about `rotation_centre_body_m`: the head's reading,
/// degrees in [0, 360), with the calibration's `yaw_offset_rad` (the camera looks along the
/// AGV's yaw + the head's reading + that offset, as the vision reads it back).
pub fn head_angle_deg(
    target: &Placement,
    pose: &Vector3<f64>,
    rotation_centre_body_m: &Vector2<f64>,
    yaw_offset_rad: f64,
) -> f64 {
    let rc = camera_at(pose, rotation_centre_body_m);
    (target.bearing_rad(&rc, pose[2]) - yaw_offset_rad)
        .to_degrees()
        .rem_euclid(360.0)
}

/// What vision's error is at this view, by the paper's Eq. 11 (the ellipse's area, mm²): the
/// tie-break between targets that all last.
fn view_cost(target: &Placement, camera_m: &Vector2<f64>) -> f64 {
    let (d, alpha) = target.view(camera_m);
    let (qx, qy) = crate::vision::eq11(d, alpha);
    qx.max(1e-4) * qy.max(1e-4)
}

/// The target the platform should look at (see the module's rule), or `None` if none is in
/// view. `path` is where the camera will be ([`camera_path`]); `current` the target it looks
/// at.
pub fn choose(
    config: &HandoverConfig,
    targets: &[Placement],
    current: Option<u16>,
    path: &[Vector2<f64>],
) -> Option<u16> {
    let config = &config.sane();
    let now = *path.first()?;
    let lasting: Vec<(f64, bool)> = targets
        .iter()
        .map(|t| (time_in_view(config, t, path), config.in_view(t, &now)))
        .collect();
    let horizon = path.len().saturating_sub(1) as f64 * config.step_s;
    decide(config, targets, current, &lasting, horizon, &now)
}

/// The rule of [`choose`] on each target's time in view (`lasting[k]`: how long, s, and
/// whether in view now) over a prediction of `horizon` s, the camera at `now`.
fn decide(
    config: &HandoverConfig,
    targets: &[Placement],
    current: Option<u16>,
    lasting: &[(f64, bool)],
    horizon: f64,
    now: &Vector2<f64>,
) -> Option<u16> {
    let lasting: Vec<(u16, f64, bool)> = targets
        .iter()
        .zip(lasting)
        .map(|(t, l)| (t.id, l.0, l.1))
        .collect();
    let kept = current.and_then(|id| lasting.iter().find(|l| l.0 == id && l.2));
    if let Some(k) = kept {
        if k.1 > config.lead_s {
            return current;
        }
    }
    let best = targets
        .iter()
        .zip(&lasting)
        .filter(|(_, l)| l.2)
        .min_by(|(ta, la), (tb, lb)| {
            // Longest in view first (all that last the horizon count the same); then the
            // better view; then the lower id (a fixed order).
            let a = la.1.min(horizon);
            let b = lb.1.min(horizon);
            b.total_cmp(&a)
                .then(view_cost(ta, now).total_cmp(&view_cost(tb, now)))
                .then(ta.id.cmp(&tb.id))
        })
        .map(|(t, l)| (t.id, l.1));
    match (kept, best) {
        // A switch costs a blind turn: it is made only for a target that lasts the lead
        // longer than the current one.
        (Some(k), Some((_, b))) if b < k.1 + config.lead_s => current,
        (_, Some((id, _))) => Some(id),
        (Some(_), None) => current,
        (None, None) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    /// Targets along a wall 6.5 m to the right of a straight path along +x, 10 m apart,
    /// facing the path (the long path's): each covers the camera 6.5 m either side (45°), and
    /// two overlap over 3 m.
    fn wall() -> Vec<Placement> {
        (0..4)
            .map(|k| Placement {
                id: k + 1,
                centre_m: Vector2::new(2.0 + 10.0 * f64::from(k), -6.5),
                normal_rad: FRAC_PI_2,
            })
            .collect()
    }

    /// Where the control centre is when its camera (2.83 m ahead) is 5.5 m past target 1,
    /// with 1 m (3.3 s) of target 1's view left and target 2 in view.
    const WALL_LATE_X: f64 = 4.67;

    fn driving(x0: f64) -> Vec<Vector2<f64>> {
        camera_path(
            &HandoverConfig::default(),
            &Vector3::new(x0, 0.0, 0.0),
            &Twist {
                vx_mps: 0.3,
                vy_mps: 0.0,
                omega_radps: 0.0,
            },
            &Vector2::new(2.83, 0.0),
        )
    }

    #[test]
    fn views_and_bearings_are_measured_from_the_normal_and_the_axis() {
        let t = wall()[0];
        let (d, alpha) = t.view(&Vector2::new(2.0, 0.0));
        assert!((d - 6.5).abs() < 1e-12 && alpha.abs() < 1e-12);
        let (_, alpha) = t.view(&Vector2::new(8.5, 0.0));
        assert!(
            (alpha + std::f64::consts::FRAC_PI_4).abs() < 1e-12,
            "{alpha}"
        );
        // An AGV heading +x sees the target to its right: −90°.
        assert!((t.bearing_rad(&Vector2::new(2.0, 0.0), 0.0) + FRAC_PI_2).abs() < 1e-12);
        let c = HandoverConfig::default();
        assert!(c.in_view(&t, &Vector2::new(2.0, 0.0)));
        assert!(
            !c.in_view(&t, &Vector2::new(2.0, -4.0)),
            "3.5 m is the nearest"
        );
        assert!(
            !c.in_view(&t, &Vector2::new(12.0, 0.0)),
            "57° off the normal"
        );
    }

    #[test]
    fn the_head_points_the_camera_at_the_target_through_the_calibrations_offset() {
        let t = wall()[0];
        // The AGV at x = −0.83 heading +x: its camera (2.83 m ahead) straight across from
        // target 1, which is to its right: the camera must look along −90°.
        let pose = Vector3::new(-0.83, 0.0, 0.0);
        let b = Vector2::new(2.83, 0.0);
        assert!((head_angle_deg(&t, &pose, &b, 0.0) - 270.0).abs() < 1e-9);
        // A head mounted looking backwards (the offset 180°) reads 90° for the same view.
        let back = head_angle_deg(&t, &pose, &b, std::f64::consts::PI);
        assert!((back - 90.0).abs() < 1e-9, "{back}");
        // Heading +y, the same camera position: the target is behind-right, at −180°.
        let turned = Vector3::new(2.0, -2.83, FRAC_PI_2);
        let a = head_angle_deg(&t, &turned, &b, 0.0);
        assert!((a - 180.0).abs() < 1e-9, "{a}");
    }

    #[test]
    fn the_camera_ahead_follows_the_twist() {
        let at = driving(0.0);
        assert_eq!(at.len(), 81, "20 s in 0.25 s steps");
        assert!((at[0] - Vector2::new(2.83, 0.0)).norm() < 1e-12);
        assert!((at[40] - Vector2::new(5.83, 0.0)).norm() < 1e-12);
        // Turning in place about the control centre, the camera keeps its 2.83 m: after
        // π/2 at 0.1 rad/s it is to the left.
        let c = HandoverConfig {
            step_s: FRAC_PI_2 / 0.1 / 8.0,
            horizon_s: FRAC_PI_2 / 0.1,
            ..HandoverConfig::default()
        };
        let turn = camera_path(
            &c,
            &Vector3::zeros(),
            &Twist {
                vx_mps: 0.0,
                vy_mps: 0.0,
                omega_radps: 0.1,
            },
            &Vector2::new(2.83, 0.0),
        );
        let last = turn.last().unwrap();
        assert!((last - Vector2::new(0.0, 2.83)).norm() < 1e-9, "{last}");
    }

    #[test]
    fn the_current_target_is_kept_while_it_lasts_and_left_in_time() {
        let c = HandoverConfig::default();
        let targets = wall();
        // The camera at x = 2.83: target 1 is straight across; it lasts well beyond the lead.
        assert_eq!(choose(&c, &targets, None, &driving(0.0)), Some(1));
        // Where targets 1 and 2 overlap, the current one is kept while it lasts longer than
        // the lead …
        let overlap = driving(3.17); // camera at 6.0: 4 m past 1, 6 m before 2
        assert!(c.in_view(&targets[0], &overlap[0]) && c.in_view(&targets[1], &overlap[0]));
        let left = time_in_view(&c, &targets[0], &overlap);
        assert!(left > c.lead_s, "{left}");
        assert_eq!(choose(&c, &targets, Some(1), &overlap), Some(1));
        assert_eq!(choose(&c, &targets, Some(2), &overlap), Some(2));
        // … and left before it leaves the band: with less than the lead left, 2 is taken.
        let late = driving(WALL_LATE_X);
        let left = time_in_view(&c, &targets[0], &late);
        assert!(left > 0.0 && left <= c.lead_s, "{left}");
        assert_eq!(choose(&c, &targets, Some(1), &late), Some(2));
        // Along the whole wall, every switch goes to the next target, never back, and no
        // moment is without one in view.
        let mut current = None;
        let mut order = Vec::new();
        for k in 0..=(35.0 / 0.3 / 0.5) as usize {
            let at = driving(-2.0 + 0.3 * 0.5 * k as f64);
            current = choose(&c, &targets, current, &at);
            let id = current.expect("a target in view everywhere along the wall");
            let t = targets.iter().find(|t| t.id == id).unwrap();
            assert!(c.in_view(t, &at[0]));
            if order.last() != Some(&id) {
                order.push(id);
            }
        }
        assert_eq!(order, vec![1, 2, 3, 4]);
    }

    #[test]
    fn among_targets_that_all_last_the_better_view_wins_and_none_in_view_is_none() {
        let c = HandoverConfig::default();
        // Standing still 7 m in front of target 1 and 9 m from a second one, both in view for
        // ever: the nearer, head-on one.
        // (The far one has the lower id: the id is the last tie-break.)
        let far = Placement {
            id: 1,
            centre_m: Vector2::new(2.0, -8.5),
            normal_rad: FRAC_PI_2,
        };
        let near = Placement { id: 9, ..wall()[0] };
        let still = vec![Vector2::new(2.0, 0.5); 81];
        let targets = [far, near];
        assert_eq!(choose(&c, &targets, None, &still), Some(9));
        // Looking at the far one, it is kept: both last for ever.
        assert_eq!(choose(&c, &targets, Some(1), &still), Some(1));
        // Nothing in view: none, and a current target out of view is dropped.
        let away = vec![Vector2::new(-30.0, 0.0); 81];
        assert_eq!(choose(&c, &targets, Some(1), &away), None);
        assert_eq!(choose(&c, &targets, Some(1), &[]), None);
    }

    #[test]
    fn a_switch_is_made_only_for_a_target_that_lasts_the_lead_longer() {
        let c = HandoverConfig::default();
        let targets = wall();
        // Where targets 1 and 2 overlap and 1 has less than the lead left.
        let full = driving(WALL_LATE_X);
        let left = time_in_view(&c, &targets[0], &full);
        assert!(left > 0.0 && left < c.lead_s, "{left}");
        // A path that ends short (the AGV stops): 2 would last less than `left + lead`.
        let mut path = full.clone();
        path.truncate(((left + c.lead_s - 1.0) / c.step_s) as usize);
        let two = time_in_view(&c, &targets[1], &path);
        assert!(two > left && two < left + c.lead_s, "{two} vs {left}");
        assert_eq!(choose(&c, &targets, Some(1), &path), Some(1));
        // With the whole path ahead, 2 lasts long enough: switch.
        assert_eq!(choose(&c, &targets, Some(1), &full), Some(2));
    }

    #[test]
    fn while_the_other_camera_is_blind_a_turn_waits_until_the_target_leaves() {
        let c = HandoverConfig::default();
        let targets = wall();
        let late = driving(WALL_LATE_X);
        // Alone, it would turn to 2 now (3.3 s of 1 left); with the other camera blind it
        // keeps 1 …
        assert_eq!(choose(&c, &targets, Some(1), &late), Some(2));
        assert_eq!(
            choose_giving_way(&c, &targets, Some(1), &late, true),
            Some(1)
        );
        assert_eq!(
            choose_giving_way(&c, &targets, Some(1), &late, false),
            Some(2)
        );
        // … until less than `give_way_s` is left (0.25 m from the edge: about 0.8 s).
        let last = driving(WALL_LATE_X + 0.75);
        let left = time_in_view(&c, &targets[0], &last);
        assert!(left <= c.give_way_s, "{left}");
        assert_eq!(
            choose_giving_way(&c, &targets, Some(1), &last, true),
            Some(2)
        );
    }

    #[test]
    fn coverage_along_a_path_finds_the_hand_overs_and_the_gaps() {
        let c = HandoverConfig::default();
        // Driving 0.3 m/s along the wall from x = −2 to 33 (the camera 0.83–35.8 m): 1 → 2 →
        // 3 → 4, no gap.
        let path: Vec<(f64, Vector3<f64>)> = (0..=1167)
            .map(|k| {
                let t = k as f64 * 0.1;
                (t, Vector3::new(-2.0 + 0.3 * t, 0.0, 0.0))
            })
            .collect();
        let b = Vector2::new(2.83, 0.0);
        let full = coverage(&c, &wall(), &path, &b);
        let ids: Vec<Option<u16>> = full.handovers.iter().map(|h| h.to).collect();
        assert_eq!(ids, vec![Some(1), Some(2), Some(3), Some(4)]);
        assert!(full.gaps.is_empty(), "{:?}", full.gaps);
        assert!((full.covered_s - full.path_s).abs() < 1e-9);
        // Without target 3, a gap where only it covers the camera: after 2 (camera x up to
        // 18.5 m), before 4 (from 25.5 m): 7 m at 0.3 m/s, 23.3 s.
        let holes: Vec<Placement> = wall().into_iter().filter(|p| p.id != 3).collect();
        let part = coverage(&c, &holes, &path, &b);
        assert_eq!(part.gaps.len(), 1, "{:?}", part.gaps);
        let (a, z) = part.gaps[0];
        assert!(((z - a) - 7.0 / 0.3).abs() < 0.6, "{:?}", part.gaps);
        assert!((a - (18.5 - 0.83) / 0.3).abs() < 0.6, "{:?}", part.gaps);
        assert!((part.path_s - part.covered_s - (z - a)).abs() < 1e-9);
        assert!(
            part.handovers.iter().any(|h| h.to.is_none()),
            "the camera loses its target"
        );
        assert_eq!(coverage(&c, &wall(), &[], &b), Coverage::default());
        // Each planned hand-over leaves the old target while it is still in view (the rule
        // switches when the next one is in view and the old has less than the lead left).
        for h in &full.handovers[1..] {
            assert!(h.overlap_s > 0.0 && h.overlap_s <= c.lead_s, "{h:?}");
        }
        // The same route given by its two ends only: interpolated, the same verdict.
        let ends = [path[0], path[path.len() - 1]];
        let sparse = coverage(&c, &wall(), &ends, &b);
        assert!(sparse.gaps.is_empty());
        assert_eq!(sparse.handovers.len(), 4);
        let sparse_holes = coverage(&c, &holes, &ends, &b);
        assert_eq!(sparse_holes.gaps, part.gaps);
        // The end counts: a last row far from every target is a gap there, and a route of one
        // moment nowhere near a target is not covered.
        let mut away = path.clone();
        away.push((116.8, Vector3::new(500.0, 0.0, 0.0)));
        let end = coverage(&c, &wall(), &away, &b);
        assert!(
            end.gaps
                .last()
                .is_some_and(|g| g.1 == end.path_s && g.0 > 116.0),
            "{:?}",
            end.gaps
        );
        let lone = [(3.0, Vector3::new(500.0, 0.0, 0.0)); 2];
        let nowhere = coverage(&c, &wall(), &lone, &b);
        assert_eq!((nowhere.path_s, nowhere.gaps.len()), (0.0, 1));
    }

    #[test]
    fn unusable_settings_are_made_usable_and_never_hang() {
        let bad = HandoverConfig {
            step_s: f64::INFINITY,
            horizon_s: f64::NAN,
            lead_s: -3.0,
            ..HandoverConfig::default()
        };
        let s = bad.sane();
        assert!(
            s.step_s == 0.25 && s.horizon_s == 20.0 && s.lead_s == 0.0,
            "{s:?}"
        );
        let huge = HandoverConfig { step_s: 1e9, ..bad };
        assert_eq!(huge.sane().step_s, 10.0);
        let path = camera_path(
            &HandoverConfig {
                step_s: 0.0,
                horizon_s: 1e12,
                ..bad
            },
            &Vector3::zeros(),
            &Twist::default(),
            &Vector2::new(2.83, 0.0),
        );
        assert_eq!(path.len(), 60_001, "600 s in 0.01 s steps at most");
        assert!(time_in_view(&bad, &wall()[0], &path).is_finite());
    }
}

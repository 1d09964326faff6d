//! Can the vision tell the targets of a hall apart (docs/targets.md)? A check of LED layouts by
//! the vision itself, and a generator of layouts that pass it.
//!
//! **The check.** Each target is seen from a grid of views (distances across the working band,
//! bearings off its normal, from either side of the board, since the LEDs cannot say which is
//! the front). From each view its visible LEDs become blobs (with a little centroid noise),
//! all of them and random subsets of as few as `min_leds`; each blob set is handed to the
//! correspondence with no prediction, as the vision does when it has lost track: every target
//! alone, then the vision's choice among them ([`choose`]: the most LEDs, then the lowest RMS).
//! - the choice is *another* target: a **confusion** (that target's pose would be reported, in
//!   the wrong place);
//! - the choice is the right target with any LED wrong: a **self-confusion** (a wrong pose of
//!   the right target: a shifted subset of a regular grid);
//! - no target matched: a **miss** (an outage, not an error);
//! - another target, alone, also matched, but the choice was right: counted (`alone`), as how
//!   close the layouts come.
//!
//! A set passes when there is no confusion and no self-confusion. The check is empirical, not a
//! proof: it tries the views of its grid and the subsets it draws, with the real search.
//!
//! **The generator.** [`irregular`] draws a layout of the reference board's size (560 × 320
//! mm, 16 LEDs): no grid, at least 60 mm between LEDs in the plane, every LED at its own height
//! (≥ 10 mm apart, for the paper's sort by height), depth offsets 0–60 mm.

use crate::blobs::Blob;
use crate::camera::Camera;
use crate::pnp::Pose;
use crate::target::{Led, Target};
use crate::vision::{choose, correspond, in_image, most_leds, VisionConfig};
use nalgebra::{Rotation3, Vector2, Vector3};
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, StandardUniform};

/// The views and blob sets the check tries.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckGrid {
    /// Camera–target distances, m.
    pub distances_m: Vec<f64>,
    /// Bearings off the board's normal, deg.
    pub bearings_deg: Vec<f64>,
    /// Random subsets of the visible LEDs per view (besides all of them).
    pub subsets: usize,
    /// Centroid noise σ of each blob, px.
    pub noise_px: f64,
    /// Seed of the subsets and the noise.
    pub seed: u64,
}

impl Default for CheckGrid {
    /// The working band of docs/design.md (3.5–10 m, ±50° off the normal), every 10°, from
    /// both sides; 4 subsets a view; 0.1 px noise (the renderer's vibration jitter).
    fn default() -> Self {
        Self {
            distances_m: vec![3.5, 5.0, 7.0, 10.0],
            bearings_deg: (-5..=5).map(|k| f64::from(k) * 10.0).collect(),
            subsets: 4,
            noise_px: 0.1,
            seed: 1,
        }
    }
}

impl CheckGrid {
    /// Refuses a grid that is empty or not finite, or would take absurdly long.
    pub fn validate(&self) -> Result<(), String> {
        if self.distances_m.is_empty() || self.bearings_deg.is_empty() {
            return Err("the grid needs at least one distance and one bearing".into());
        }
        if let Some(d) = self
            .distances_m
            .iter()
            .find(|d| !(d.is_finite() && (0.5..=100.0).contains(*d)))
        {
            return Err(format!("distance {d} m: 0.5 to 100 m"));
        }
        if let Some(b) = self
            .bearings_deg
            .iter()
            .find(|b| !(b.is_finite() && b.abs() <= 85.0))
        {
            return Err(format!("bearing {b}°: −85° to 85°"));
        }
        if self.distances_m.len() * self.bearings_deg.len() > 10_000 {
            return Err("more than 10 000 views".into());
        }
        if self.subsets > 100 {
            return Err(format!("{} subsets a view: at most 100", self.subsets));
        }
        if !(self.noise_px.is_finite() && (0.0..=5.0).contains(&self.noise_px)) {
            return Err(format!("noise {} px: 0 to 5 px", self.noise_px));
        }
        Ok(())
    }

    /// The blob sets one target gives: views × sides × (1 + subsets).
    pub fn trials_per_target(&self) -> usize {
        self.distances_m.len() * self.bearings_deg.len() * 2 * (1 + self.subsets)
    }

    /// The most searches a check may run (each ≈ 2–9 ms: about 3 h on two cores).
    pub const MAX_SEARCHES: usize = 5_000_000;

    /// [`CheckGrid::validate`], and refuses a check of `targets` targets that would run more
    /// than [`CheckGrid::MAX_SEARCHES`] searches (every blob set against every target).
    pub fn validate_for(&self, targets: usize) -> Result<(), String> {
        self.validate()?;
        let searches = self
            .trials_per_target()
            .saturating_mul(targets)
            .saturating_mul(targets);
        if searches > Self::MAX_SEARCHES {
            return Err(format!(
                "{targets} targets × {} blob sets each × {targets} targets = {searches} searches: at most {}",
                self.trials_per_target(),
                Self::MAX_SEARCHES
            ));
        }
        Ok(())
    }
}

/// One blob set matched wrongly.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Confusion {
    /// The target the blobs came from (its id).
    pub seen: u32,
    /// The target they were matched as (its id; the same for a self-confusion).
    pub matched_as: u32,
    /// The view: distance, m.
    pub distance_m: f64,
    /// Bearing off the normal, deg.
    pub bearing_deg: f64,
    /// Seen from the side the normal points to (`true`) or the other.
    pub front: bool,
    /// LEDs in the blob set.
    pub leds_visible: usize,
    /// LEDs the wrong match used.
    pub leds_matched: usize,
    /// Its reprojection RMS, px.
    pub rms_px: f64,
    /// How far the camera centre it gave is from the true one, mm.
    pub camera_error_mm: f64,
}

/// The check's result.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct CheckReport {
    /// Targets checked.
    pub targets: usize,
    /// Blob sets tried (each against every target).
    pub trials: usize,
    /// Views that showed fewer than `min_leds` LEDs (no blob set: outside the camera's view).
    pub empty_views: usize,
    /// Blob sets matched as another target.
    pub confusions: Vec<Confusion>,
    /// Blob sets matched as their own target with a wrong LED.
    pub self_confusions: Vec<Confusion>,
    /// Another target, tried alone, also matched the blobs, and the choice among the targets
    /// (more LEDs, then a lower RMS) took the right one: how close the layouts come.
    pub alone: Vec<Confusion>,
    /// Blob sets their own target was not found in, per target id: `(id, misses)`.
    pub misses: Vec<(u32, usize)>,
    /// Of those, with all the view's LEDs (not a subset).
    pub misses_full: Vec<(u32, usize)>,
}

impl CheckReport {
    /// No confusion and no self-confusion.
    pub fn passed(&self) -> bool {
        self.confusions.is_empty() && self.self_confusions.is_empty()
    }
}

/// The camera `d_m` from `target`'s centre, `bearing` off its normal (`front`: on the normal's
/// side), looking at the centre, with `roll` about its optical axis.
pub fn view_of(target: &Target, d_m: f64, bearing: f64, front: bool, roll: f64) -> Pose {
    let n = if front { target.normal } else { -target.normal };
    let dir = Rotation3::from_axis_angle(&Vector3::z_axis(), bearing) * n;
    let c = target.centre_m + dir * d_m;
    let to = target.centre_m - c;
    Pose::looking(c, to[1].atan2(to[0]), (to[2] / to.norm()).asin(), roll)
}

/// One view's blob sets: `(LED indices, blobs)`, all visible LEDs first.
fn blob_sets(
    camera: &Camera,
    target: &Target,
    pose: &Pose,
    grid: &CheckGrid,
    min_leds: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(Vec<usize>, Vec<Blob>)> {
    let seen: Vec<(usize, Vector2<f64>)> = target
        .leds
        .iter()
        .enumerate()
        .filter_map(|(i, l)| {
            camera
                .project(&pose.to_camera(&l.position_m))
                .map(|p| (i, p))
        })
        .filter(|(_, p)| in_image(camera, p))
        .collect();
    if seen.len() < min_leds {
        return Vec::new();
    }
    let mut sets = vec![(0..seen.len()).collect::<Vec<usize>>()];
    for _ in 0..grid.subsets {
        // A random subset of min_leds..=min(10, n) LEDs (a partial occlusion).
        let top = seen.len().min(10).max(min_leds);
        let u: f64 = StandardUniform.sample(rng);
        let k = min_leds + ((u * (top - min_leds + 1) as f64) as usize).min(top - min_leds);
        let mut idx: Vec<usize> = (0..seen.len()).collect();
        for i in 0..k {
            let u: f64 = StandardUniform.sample(rng);
            let j = i + ((u * (idx.len() - i) as f64) as usize).min(idx.len() - i - 1);
            idx.swap(i, j);
        }
        idx.truncate(k);
        idx.sort_unstable();
        sets.push(idx);
    }
    sets.into_iter()
        .map(|set| {
            let blobs = set
                .iter()
                .map(|&s| {
                    let n = Vector2::new(
                        StandardNormal.sample(&mut *rng),
                        StandardNormal.sample(&mut *rng),
                    );
                    Blob {
                        centre: seen[s].1 + n * grid.noise_px,
                        pixels: 30,
                        peak: 200,
                        inertia_ratio: 1.0,
                        repeatability: 5,
                    }
                })
                .collect();
            (set.iter().map(|&s| seen[s].0).collect(), blobs)
        })
        .collect()
}

/// Checks that the vision tells `targets` apart (see the module's documentation). `progress`
/// is called with (blob sets done, blob sets in all) as the work proceeds; `threads` share it.
pub fn check(
    camera: &Camera,
    targets: &[(u32, &Target)],
    config: &VisionConfig,
    grid: &CheckGrid,
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> CheckReport {
    check_involving(camera, targets, config, grid, None, threads, progress)
}

/// [`check`], limited to the pairs that involve the target at index `involving` (its views
/// against every target, every other's views against it), when given: a new layout against
/// a set already checked.
pub fn check_involving(
    camera: &Camera,
    targets: &[(u32, &Target)],
    config: &VisionConfig,
    grid: &CheckGrid,
    involving: Option<usize>,
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> CheckReport {
    // Every (seen target, view) is one job; each draws from its own seed.
    let mut jobs = Vec::new();
    for (t, _) in targets.iter().enumerate() {
        for &d in &grid.distances_m {
            for &b in &grid.bearings_deg {
                for front in [true, false] {
                    jobs.push((t, d, b, front));
                }
            }
        }
    }
    let total = jobs.len() * (1 + grid.subsets);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let next = std::sync::atomic::AtomicUsize::new(0);
    /// What one job (a target seen from one view) found.
    #[derive(Default)]
    struct Tally {
        seen: usize,
        confusions: Vec<Confusion>,
        self_confusions: Vec<Confusion>,
        alone: Vec<Confusion>,
        misses: usize,
        misses_full: usize,
        tried: usize,
        empty: bool,
    }
    let run = || -> Vec<Tally> {
        let mut out = Vec::new();
        loop {
            let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(&(t, d, b, front)) = jobs.get(j) else {
                break;
            };
            let (seen_id, target) = targets[t];
            let pose = view_of(target, d, b.to_radians(), front, 0.0);
            let mut rng = ChaCha8Rng::seed_from_u64(
                grid.seed ^ (j as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
            );
            let sets = blob_sets(camera, target, &pose, grid, config.min_leds, &mut rng);
            let mut tally = Tally {
                seen: t,
                tried: sets.len(),
                empty: sets.is_empty(),
                ..Tally::default()
            };
            // With `involving`, a target already checked is judged only on whether the new one
            // takes its LEDs (its own faults were there before).
            let judged = involving.is_none_or(|i| i == t);
            // The targets each blob set is tried against.
            let tried: Vec<usize> = (0..targets.len())
                .filter(|&o| involving.is_none_or(|i| i == t || i == o || o == t))
                .collect();
            for (k, (leds, blobs)) in sets.iter().enumerate() {
                let confusion = |id: u32, c: &crate::vision::Correspondence| Confusion {
                    seen: seen_id,
                    matched_as: id,
                    distance_m: d,
                    bearing_deg: b,
                    front,
                    leds_visible: blobs.len(),
                    leds_matched: c.pairs.len(),
                    rms_px: c.solution.rms_px,
                    camera_error_mm: (c.solution.pose.camera_centre() - pose.camera_centre())
                        .norm()
                        * 1e3,
                };
                // Each target alone, as the search when lost tries them; then the vision's
                // choice among them (`vision::choose`, as `correspond_set` makes it).
                let results: Vec<(usize, Option<crate::vision::Correspondence>)> = tried
                    .iter()
                    .map(|&o| {
                        (
                            o,
                            correspond(camera, targets[o].1, blobs, None, config).ok(),
                        )
                    })
                    .collect();
                let others: Vec<(usize, crate::vision::Correspondence)> = results
                    .iter()
                    .filter(|(o, _)| *o != t)
                    .filter_map(|(o, c)| Some((*o, c.clone()?)))
                    .collect();
                let most = most_leds(tried.iter().map(|&o| targets[o].1), blobs.len());
                match choose(results, most) {
                    None if !judged => {}
                    Some(chosen) if !judged && chosen.target == t => {}
                    None => {
                        tally.misses += 1;
                        if k == 0 {
                            tally.misses_full += 1;
                        }
                    }
                    Some(chosen) if chosen.target != t => {
                        let e = confusion(targets[chosen.target].0, &chosen.correspondence);
                        tally.confusions.push(e);
                    }
                    Some(chosen) => {
                        let c = &chosen.correspondence;
                        let wrong_led = c
                            .pairs
                            .iter()
                            .any(|&(led, blob)| target.leds[led].id != target.leds[leds[blob]].id);
                        if wrong_led {
                            tally.self_confusions.push(confusion(seen_id, c));
                        }
                        // The right target chosen: the others that matched alone are how close
                        // the layouts come.
                        for (o, c) in &others {
                            tally.alone.push(confusion(targets[*o].0, c));
                        }
                    }
                }
            }
            let n = done.fetch_add(1 + grid.subsets, std::sync::atomic::Ordering::Relaxed);
            progress(n + 1 + grid.subsets, total);
            out.push(tally);
        }
        out
    };
    let tallies: Vec<Tally> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads.clamp(1, 64)).map(|_| s.spawn(run)).collect();
        handles
            .into_iter()
            .flat_map(|h| match h.join() {
                Ok(v) => v,
                // A worker that panicked must not make the check pass: its panic goes on.
                Err(panic) => std::panic::resume_unwind(panic),
            })
            .collect()
    });
    let mut report = CheckReport {
        targets: targets.len(),
        misses: targets.iter().map(|(id, _)| (*id, 0)).collect(),
        misses_full: targets.iter().map(|(id, _)| (*id, 0)).collect(),
        ..CheckReport::default()
    };
    for t in tallies {
        report.trials += t.tried;
        report.empty_views += usize::from(t.empty);
        report.confusions.extend(t.confusions);
        report.self_confusions.extend(t.self_confusions);
        report.alone.extend(t.alone);
        report.misses[t.seen].1 += t.misses;
        report.misses_full[t.seen].1 += t.misses_full;
    }
    let order = |a: &Confusion, b: &Confusion| {
        (
            a.seen,
            a.matched_as,
            a.distance_m.to_bits(),
            a.bearing_deg.to_bits(),
            a.front,
        )
            .cmp(&(
                b.seen,
                b.matched_as,
                b.distance_m.to_bits(),
                b.bearing_deg.to_bits(),
                b.front,
            ))
    };
    report.confusions.sort_by(order);
    report.self_confusions.sort_by(order);
    report.alone.sort_by(order);
    report
}

/// A layout of the reference board's size drawn from `seed` (see the module's documentation),
/// its centre at `centre_m` facing +x, as the reference target `T1` is placed.
pub fn irregular(name: &str, seed: u64, centre_m: Vector3<f64>) -> Target {
    const W_MM: f64 = 560.0;
    const H_MM: f64 = 320.0;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut u = || -> f64 { StandardUniform.sample(&mut rng) };
    let mut points: Vec<Vector2<f64>> = Vec::new();
    let mut tries = 0;
    while points.len() < 16 {
        tries += 1;
        if tries > 100_000 {
            // Start again: an unlucky draw boxed itself in.
            points.clear();
            tries = 0;
        }
        let p = Vector2::new((u() - 0.5) * W_MM, (u() - 0.5) * H_MM);
        let spaced = points.iter().all(|q| (q - p).norm() >= 60.0);
        let own_height = points.iter().all(|q| (q[1] - p[1]).abs() >= 10.0);
        if spaced && own_height {
            points.push(p);
        }
    }
    // Ids top to bottom, as on the reference target's drawing.
    points.sort_by(|a, b| b[1].total_cmp(&a[1]));
    let leds = points
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let depth = (u() * 60.0 / 5.0).round() * 5.0;
            Led {
                id: k as u32,
                // Seen from +x, image right is +y.
                position_m: centre_m + Vector3::new(depth + 10.0, p[0], p[1]) * 1e-3,
            }
        })
        .collect();
    Target::new(name.to_owned(), leds).unwrap_or_else(|_| unreachable!())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_grid() -> CheckGrid {
        CheckGrid {
            distances_m: vec![4.0, 9.0],
            bearings_deg: vec![-40.0, 0.0, 30.0],
            subsets: 2,
            ..CheckGrid::default()
        }
    }

    #[test]
    fn irregular_layouts_keep_the_design_rule() {
        for seed in 0..20 {
            let t = irregular("T", seed, Vector3::zeros());
            assert_eq!(t.leds.len(), 16);
            for (i, a) in t.layout.iter().enumerate() {
                for b in &t.layout[..i] {
                    assert!((a - b).norm() >= 0.0599, "seed {seed}: spacing");
                    assert!((a[1] - b[1]).abs() >= 0.0099, "seed {seed}: heights");
                }
            }
            let (lo, hi) = t
                .depth
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &d| (a.min(d), b.max(d)));
            assert!(hi - lo <= 0.07, "{:?}", t.depth);
            assert_eq!(t, irregular("T", seed, Vector3::zeros()), "deterministic");
        }
    }

    #[test]
    fn the_same_layout_twice_is_confused_and_two_different_ones_are_not() {
        let camera = Camera::default();
        let config = VisionConfig::default();
        let a = Target::default();
        let b = irregular("T2", 7, Vector3::new(0.0, 5.0, 0.0));
        // The same board moved 5 m: every view of one is the other (a confusion, both ways).
        let twin = Target::new(
            "twin".into(),
            a.leds
                .iter()
                .map(|l| Led {
                    id: l.id,
                    position_m: l.position_m + Vector3::new(0.0, 5.0, 0.0),
                })
                .collect(),
        )
        .unwrap();
        let grid = small_grid();
        let r = check(
            &camera,
            &[(1, &a), (2, &twin)],
            &config,
            &grid,
            2,
            &|_, _| {},
        );
        assert!(!r.passed());
        assert_eq!(r.trials, 2 * grid.trials_per_target());
        // The twin's LEDs are taken for the first target's (listed first, all its LEDs matched),
        // the first's LEDs match the twin alone too.
        assert!(r
            .confusions
            .iter()
            .any(|c| c.seen == 2 && c.matched_as == 1));
        assert!(r.alone.iter().any(|c| c.seen == 1 && c.matched_as == 2));
        // A camera put metres off by the confusion (5 m, or about that for a subset matched
        // to shifted LEDs).
        let off: Vec<_> = r
            .confusions
            .iter()
            .filter(|c| c.camera_error_mm < 3000.0)
            .collect();
        assert!(off.is_empty(), "{off:#?}");
        // The reference and an irregular layout: told apart, and each found as itself.
        let r = check(&camera, &[(1, &a), (2, &b)], &config, &grid, 2, &|_, _| {});
        assert!(r.confusions.is_empty(), "{:?}", r.confusions);
        assert_eq!(r.misses_full, vec![(1, 0), (2, 0)]);
    }

    #[test]
    fn a_new_layout_is_judged_only_on_its_own_pairs() {
        // A set whose first member is confused with itself (T1's grid, on some grids) and a
        // twin of a second: checking a third layout "involving" it ignores the others' faults
        // but not a confusion with the third.
        let camera = Camera::default();
        let config = VisionConfig::default();
        let grid = small_grid();
        let b = irregular("B", 7, Vector3::new(0.0, 5.0, 0.0));
        let twin_of_b = b.placed("B2", 0.0, Vector3::new(0.0, 5.0, 0.0)).unwrap();
        let c = irregular("C", 5, Vector3::new(0.0, -5.0, 0.0));
        let list = [(1, &b), (2, &c), (3, &twin_of_b)];
        let all = check(&camera, &list, &config, &grid, 2, &|_, _| {});
        assert!(all
            .confusions
            .iter()
            .any(|x| x.seen == 3 && x.matched_as == 1));
        // Involving C: B and its twin confuse each other, but that is not C's doing.
        let only_c = check_involving(&camera, &list, &config, &grid, Some(1), 2, &|_, _| {});
        assert!(only_c.passed(), "{:?}", only_c.confusions);
        // Involving the twin: caught.
        let only_twin = check_involving(&camera, &list, &config, &grid, Some(2), 2, &|_, _| {});
        assert!(!only_twin.passed());
    }

    #[test]
    fn a_bad_grid_is_refused() {
        let mut g = CheckGrid::default();
        assert!(g.validate().is_ok());
        g.distances_m = vec![f64::NAN];
        assert!(g.validate().unwrap_err().contains("distance"));
        g.distances_m = vec![];
        assert!(g.validate().is_err());
        let g = CheckGrid {
            noise_px: f64::INFINITY,
            ..CheckGrid::default()
        };
        assert!(g.validate().unwrap_err().contains("noise"));
        let g = CheckGrid {
            subsets: 100,
            distances_m: vec![5.0; 100],
            ..CheckGrid::default()
        };
        assert!(g.validate().is_ok());
        assert!(g.validate_for(32).unwrap_err().contains("searches"));
    }
}

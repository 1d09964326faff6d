//! Several targets in one frame (docs/targets.md), on rendered frames (`mocks::render`): the
//! vision says which target it sees, and a pose never uses the LEDs of two targets.
//!
//! The hall's set is `docs/targets/example-hall.toml`: four layouts (H1–H4) drawn by `agvloc
//! targets design` that pass `agvloc targets check`.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agvloc_fusion::blobs::{detect, Blob, DetectorConfig, Image};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::files;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::{Target, TargetSet};
use agvloc_fusion::vision::{correspond, correspond_set, Correspondence, VisionConfig};
use agvloc_mocks::render::{render_targets, Frame, RenderConfig};
use nalgebra::Vector3;

fn hall() -> TargetSet {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/targets/example-hall.toml"
    );
    files::load_targets(std::path::Path::new(path)).unwrap()
}

/// For each blob, the rendered LED it is (target index, LED id), if any within 1 px.
fn truth_of(frame: &Frame, blobs: &[Blob]) -> Vec<Option<(usize, u32)>> {
    blobs
        .iter()
        .map(|b| {
            frame
                .leds
                .iter()
                .zip(&frame.led_targets)
                .find(|((_, p), _)| (p - b.centre).norm() < 1.0)
                .map(|((id, _), k)| (*k, *id))
        })
        .collect()
}

/// Every pair of `c` is an LED of target `k` matched to that LED's own blob.
fn all_pairs_of(
    set: &TargetSet,
    k: usize,
    c: &Correspondence,
    truth: &[Option<(usize, u32)>],
    what: &str,
) {
    let t = set.get(k).unwrap();
    for &(led, blob) in &c.pairs {
        assert_eq!(
            truth[blob],
            Some((k, t.leds[led].id)),
            "{what}: LED {} of target {} matched to blob {blob}, which is {:?}",
            t.leds[led].id,
            set.id(k),
            truth[blob]
        );
    }
}

/// A camera at `at` (world, m) looking along `yaw_deg`, level.
fn camera_at(at: [f64; 3], yaw_deg: f64) -> Pose {
    Pose::looking(Vector3::from(at), yaw_deg.to_radians(), 0.0, 0.0)
}

#[test]
fn two_targets_in_one_frame_are_told_apart_and_never_mixed() {
    let camera = Camera::default();
    let set = hall();
    let config = VisionConfig::default();
    let all: Vec<&Target> = set.targets().iter().collect();
    // H1 (id 1) at the origin and H2 (id 2) 1.2 m beside it, both facing +x: cameras in front
    // of the pair, looking between them, both boards in the frame.
    let (t1, t2) = (set.index_of(1).unwrap(), set.index_of(2).unwrap());
    assert_eq!((t1, t2), (0, 1), "the file lists T1 and T2 first");
    let between = (set.get(t1).unwrap().centre_m + set.get(t2).unwrap().centre_m) / 2.0;
    let mut frames = 0;
    let mut found = [0usize; 2];
    for (k, &(d, side, yaw_off)) in [
        (4.0, 0.0, 0.0),
        (6.0, -1.5, 8.0),
        (8.0, 2.0, -6.0),
        (10.0, 0.5, 0.0),
        (5.0, 1.0, -4.0),
    ]
    .iter()
    .enumerate()
    {
        let c = between + Vector3::new(d, side, 0.1);
        let to = between - c;
        let yaw = to[1].atan2(to[0]).to_degrees() + yaw_off;
        let pose = camera_at([c[0], c[1], c[2]], yaw);
        // All LEDs; then one board partly hidden (8 LEDs) with lamps; then one board cut to
        // its first 6 LEDs while the other shows all (which board alternates with the view).
        let hide: [&[u32]; 3] = [
            &[],
            &[0, 2, 4, 6, 8, 10, 12, 14],
            &[6, 7, 8, 9, 10, 11, 12, 13, 14, 15],
        ];
        for (level, hidden) in hide.iter().enumerate() {
            let rc = RenderConfig {
                seed: 500 + k as u64 * 10 + level as u64,
                lamps: if level == 1 { 4 } else { 0 },
                noise_everywhere: false,
                ..RenderConfig::default()
            };
            // Occlusion hides LED ids on every target: render one target at a time with it,
            // the other whole, and add the frames (the spots do not overlap).
            let hidden_on = if level == 0 { t1 } else { [t1, t2][k % 2] };
            let frame = {
                let mut a = render_targets(
                    &camera,
                    &[all[hidden_on]],
                    &pose,
                    &RenderConfig {
                        occluded: hidden.to_vec(),
                        ..rc.clone()
                    },
                );
                let other = if hidden_on == t1 { t2 } else { t1 };
                let b = render_targets(
                    &camera,
                    &[all[other]],
                    &pose,
                    &RenderConfig {
                        seed: rc.seed + 7,
                        lamps: 0,
                        ..rc.clone()
                    },
                );
                for (p, q) in a.pixels.iter_mut().zip(&b.pixels) {
                    *p = p.saturating_add(q.saturating_sub(4));
                }
                a.led_targets = a.led_targets.iter().map(|_| hidden_on).collect();
                a.leds.extend(b.leds);
                a.led_targets.extend(b.led_targets.iter().map(|_| other));
                a
            };
            let seen: Vec<usize> = (0..2)
                .map(|t| frame.led_targets.iter().filter(|&&x| x == t).count())
                .collect();
            assert!(
                seen.iter().all(|&n| n >= 6),
                "view {k} level {level}: {seen:?} LEDs in view"
            );
            frames += 1;
            let img = Image::new(frame.width, frame.height, &frame.pixels).unwrap();
            let blobs = detect(&img, &DetectorConfig::default());
            let truth = truth_of(&frame, &blobs);
            let what = format!("view {k} ({d} m) level {level}");
            // The set, no prediction: one of the two, with only its own LEDs, all of those.
            let id = correspond_set(&camera, &set, &blobs, None, &config)
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            assert!(
                id.target == t1 || id.target == t2,
                "{what}: target {}",
                id.target
            );
            all_pairs_of(&set, id.target, &id.correspondence, &truth, &what);
            assert_eq!(
                id.correspondence.pairs.len(),
                seen[id.target],
                "{what}: every LED of the target chosen"
            );
            // The one with more LEDs in view is chosen.
            assert!(seen[id.target] >= seen[1 - id.target], "{what}: {seen:?}");
            found[id.target] += 1;
            // Each target alone: never a blob of the other.
            for t in [t1, t2] {
                let c = correspond(&camera, set.get(t).unwrap(), &blobs, None, &config)
                    .unwrap_or_else(|e| panic!("{what}, target {} alone: {e}", set.id(t)));
                all_pairs_of(
                    &set,
                    t,
                    &c,
                    &truth,
                    &format!("{what}, target {} alone", set.id(t)),
                );
                assert_eq!(c.pairs.len(), seen[t], "{what}: target {}", set.id(t));
            }
            // Tracking from the true pose on either target keeps that target (a hand-over is
            // the platform's choice, not the vision's).
            for t in [t1, t2] {
                let id = correspond_set(&camera, &set, &blobs, Some((t, &pose)), &config).unwrap();
                assert_eq!(id.target, t, "{what}: tracking on {}", set.id(t));
                all_pairs_of(
                    &set,
                    t,
                    &id.correspondence,
                    &truth,
                    &format!("{what}, tracking"),
                );
            }
        }
    }
    assert_eq!(frames, 15);
    assert!(
        found[t1] > 0 && found[t2] > 0,
        "both chosen somewhere: {found:?}"
    );
}

#[test]
fn a_lost_vision_finds_whichever_target_is_in_view() {
    let camera = Camera::default();
    let set = hall();
    let config = VisionConfig::default();
    let all: Vec<&Target> = set.targets().iter().collect();
    for (k, t) in set.targets().iter().enumerate() {
        for (d, bearing) in [(3.5, 20.0), (7.0, -35.0), (10.0, 0.0)] {
            let pose =
                agvloc_fusion::distinguish::view_of(t, d, f64::to_radians(bearing), true, 0.0);
            // Every target of the hall rendered: those out of view give no spots.
            let frame = render_targets(
                &camera,
                &all,
                &pose,
                &RenderConfig {
                    seed: 900 + k as u64,
                    noise_everywhere: false,
                    ..RenderConfig::default()
                },
            );
            let img = Image::new(frame.width, frame.height, &frame.pixels).unwrap();
            let blobs = detect(&img, &DetectorConfig::default());
            let truth = truth_of(&frame, &blobs);
            let what = format!("target {} from {d} m {bearing}°", set.id(k));
            let seen: Vec<usize> = (0..set.len())
                .map(|t| frame.led_targets.iter().filter(|&&x| x == t).count())
                .collect();
            let most = *seen.iter().max().unwrap();
            let id = correspond_set(&camera, &set, &blobs, None, &config)
                .unwrap_or_else(|e| panic!("{what}: {e}"));
            // The target with most LEDs in view (this one, unless a neighbour shows as many),
            // with all its LEDs and only its own.
            assert_eq!(seen[id.target], most, "{what}: {seen:?}");
            if seen.iter().filter(|&&n| n >= config.min_leds).count() == 1 {
                assert_eq!(id.target, k, "{what}");
            }
            all_pairs_of(&set, id.target, &id.correspondence, &truth, &what);
            assert_eq!(id.correspondence.pairs.len(), most, "{what}");
            if id.target == k {
                let err =
                    (id.correspondence.solution.pose.camera_centre() - pose.camera_centre()).norm();
                assert!(err < 0.01, "{what}: camera {:.1} mm off", err * 1e3);
            }
            // Tracking from the true pose but on the wrong target: the predicted target if it is
            // in view too (tracking keeps its target), else the one in view; never a mix.
            let other = (k + 1) % set.len();
            let id = correspond_set(&camera, &set, &blobs, Some((other, &pose)), &config).unwrap();
            // Tracked, not searched: from the predicted target, or one the prediction shows.
            assert_eq!(
                id.correspondence.method,
                agvloc_fusion::vision::Method::Tracking,
                "{what}"
            );
            if seen[other] >= config.min_leds {
                assert_eq!(id.target, other, "{what}: predicted on {}", set.id(other));
            }
            assert!(seen[id.target] >= config.min_leds, "{what}");
            all_pairs_of(
                &set,
                id.target,
                &id.correspondence,
                &truth,
                &format!("{what}, tracking"),
            );
        }
    }
}

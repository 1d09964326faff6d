//! From an image to the camera's pose (docs/design.md §3.1–3.3, 3.7): blobs, correspondence with the
//! target's LEDs, PnP, and the rotation centre's pose in the world.
//!
//! Correspondence, in order:
//! 1. **Tracking**: with a predicted pose, each LED takes the nearest blob to its predicted
//!    pixel within a gate.
//! 2. **The paper's hypothesis**: with exactly as many blobs as LEDs, sorted by image height
//!    against the LEDs sorted by world height.
//! 3. **Search**: pairs of neighbouring blobs against pairs of neighbouring LEDs of the
//!    target's layout give a similarity (roll, scale, shift; both sides of the board); the ones
//!    that predict most blobs are refined by an affine fit and tried.
//!
//! Every hypothesis is verified: PnP on its pairs, the LEDs reassigned from the refined pose
//! within a tight gate, PnP again; it stands if at least `min_leds` LEDs fit with an RMS
//! reprojection error below `max_rms_px`. Blobs no LED claims are reported as unused; LEDs
//! without a blob near their reprojection as not found.

use crate::blobs::{detect, Blob, DetectorConfig, Image, Pixel};
use crate::camera::Camera;
use crate::pnp::{solve_pnp_from, Pose, PoseSolution};
use crate::target::{Target, TargetSet};
use nalgebra::{Matrix2, Matrix3, SMatrix, Vector2, Vector3};
use std::time::Instant;

/// Settings of the vision pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// The blob detector's.
    pub detector: DetectorConfig,
    /// Gate of tracking (distance of a blob from its LED's predicted pixel), px.
    pub tracking_gate_px: f64,
    /// Gate of the final assignment from the refined pose, px.
    pub verify_gate_px: f64,
    /// A verified pose's largest RMS reprojection error, px.
    pub max_rms_px: f64,
    /// Fewest LEDs a pose may use.
    pub min_leds: usize,
    /// Camera–target distances the search considers, m.
    pub range_m: (f64, f64),
    /// Largest image roll the search considers, rad.
    pub max_roll_rad: f64,
    /// The search considers at most this many blobs (the most repeatable, then brightest):
    /// its cost grows with the square of the blobs, and a frame full of glare must not stall.
    pub max_search_blobs: usize,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            detector: DetectorConfig::default(),
            tracking_gate_px: 10.0,
            verify_gate_px: 3.0,
            max_rms_px: 1.0,
            min_leds: 6,
            range_m: (3.0, 11.0),
            max_roll_rad: 20f64.to_radians(),
            max_search_blobs: 40,
        }
    }
}

/// How the correspondence was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// From the predicted pose.
    Tracking,
    /// The paper's sort by height.
    SortByHeight,
    /// The similarity search.
    Search,
}

impl Method {
    /// Its name in JSON.
    pub fn name(self) -> &'static str {
        match self {
            Method::Tracking => "tracking",
            Method::SortByHeight => "sort_by_height",
            Method::Search => "search",
        }
    }
}

/// Why an LED is not in the pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejected {
    /// No blob within the gate of its reprojection (occluded, too dim, off the image).
    NotFound,
    /// Its nearest blob is taken by another LED closer to it.
    Taken,
}

/// A verified correspondence and pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Correspondence {
    /// `(LED index in the target, blob index)` pairs used.
    pub pairs: Vec<(usize, usize)>,
    /// The pose and its quality.
    pub solution: PoseSolution,
    /// How it was found.
    pub method: Method,
    /// The LEDs not used, with why.
    pub rejected: Vec<(usize, Rejected)>,
}

/// Vision found no pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VisionError {
    /// Too few blobs.
    #[error("{found} blobs found: a pose needs at least {needed} LEDs")]
    TooFewBlobs {
        /// Blobs found.
        found: usize,
        /// LEDs needed.
        needed: usize,
    },
    /// No hypothesis passed verification.
    #[error("no correspondence of the {blobs} blobs with the target's LEDs passed verification (best: {best_leds} LEDs, {best_rms_px:.2} px RMS)")]
    NoCorrespondence {
        /// Blobs found.
        blobs: usize,
        /// LEDs of the best hypothesis.
        best_leds: usize,
        /// Its RMS, px (∞ if none).
        best_rms_px: f64,
    },
}

/// `(LED, blob)` pairs and the LEDs left out, with why.
type Assignment = (Vec<(usize, usize)>, Vec<(usize, Rejected)>);

/// A search hypothesis: pairs predicted, the view (mirror, bearing), the pairs.
type Hypothesis = (usize, (f64, f64), Vec<(usize, usize)>);

/// Assigns blobs to LEDs from a pose: each LED's reprojection takes its nearest free blob
/// within `gate` (closest pairs first).
fn assign(camera: &Camera, target: &Target, blobs: &[Blob], pose: &Pose, gate: f64) -> Assignment {
    let predicted: Vec<Option<Vector2<f64>>> = target
        .leds
        .iter()
        .map(|l| camera.project(&pose.to_camera(&l.position_m)))
        .collect();
    predict_assign(&predicted, blobs, gate)
}

fn predict_assign(predicted: &[Option<Vector2<f64>>], blobs: &[Blob], gate: f64) -> Assignment {
    let mut cand = Vec::new();
    for (i, p) in predicted.iter().enumerate() {
        let Some(p) = p else { continue };
        for (j, b) in blobs.iter().enumerate() {
            let d = (b.centre - p).norm();
            if d <= gate {
                cand.push((d, i, j));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut led_used = vec![false; predicted.len()];
    let mut blob_used = vec![false; blobs.len()];
    let mut had_candidate = vec![false; predicted.len()];
    let mut pairs = Vec::new();
    for &(_, i, j) in &cand {
        had_candidate[i] = true;
        if !led_used[i] && !blob_used[j] {
            led_used[i] = true;
            blob_used[j] = true;
            pairs.push((i, j));
        }
    }
    let rejected = (0..predicted.len())
        .filter(|&i| !led_used[i])
        .map(|i| {
            (
                i,
                if had_candidate[i] {
                    Rejected::Taken
                } else {
                    Rejected::NotFound
                },
            )
        })
        .collect();
    pairs.sort_unstable();
    (pairs, rejected)
}

fn pnp_on(
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    pairs: &[(usize, usize)],
    start: Option<&Pose>,
) -> Option<PoseSolution> {
    let world: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|&(i, _)| target.leds[i].position_m)
        .collect();
    let px: Vec<Vector2<f64>> = pairs.iter().map(|&(_, j)| blobs[j].centre).collect();
    solve_pnp_from(camera, &world, &px, start).ok()
}

/// PnP on `pairs`, reassignment from the pose within the verify gate, PnP again.
fn verify(
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    pairs: &[(usize, usize)],
    method: Method,
    start: Option<&Pose>,
    config: &VisionConfig,
) -> Option<Correspondence> {
    if pairs.len() < config.min_leds {
        return None;
    }
    let first = pnp_on(camera, target, blobs, pairs, start)?;
    // The first pose may carry wrong pairs: reassign, generously, then tightly.
    let mut pose = first.pose;
    let mut last = None;
    for gate in [3.0 * config.verify_gate_px, config.verify_gate_px] {
        let (p, rejected) = assign(camera, target, blobs, &pose, gate);
        if p.len() < config.min_leds {
            return None;
        }
        let s = pnp_on(camera, target, blobs, &p, Some(&pose))?;
        pose = s.pose;
        last = Some((p, rejected, s));
    }
    let (pairs, rejected, solution) = last?;
    (solution.rms_px <= config.max_rms_px && pairs.len() >= config.min_leds).then_some(
        Correspondence {
            pairs,
            solution,
            method,
            rejected,
        },
    )
}

fn better(a: &Correspondence, b: Option<&Correspondence>) -> bool {
    match b {
        None => true,
        Some(b) => {
            a.pairs.len() > b.pairs.len()
                || (a.pairs.len() == b.pairs.len() && a.solution.rms_px < b.solution.rms_px)
        }
    }
}

/// The K nearest other points of each point.
fn neighbours(points: &[Vector2<f64>], k: usize) -> Vec<Vec<usize>> {
    (0..points.len())
        .map(|i| {
            let mut d: Vec<(f64, usize)> = (0..points.len())
                .filter(|&j| j != i)
                .map(|j| ((points[j] - points[i]).norm_squared(), j))
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0));
            d.into_iter().take(k).map(|x| x.1).collect()
        })
        .collect()
}

/// Least-squares affine map `q ↦ A q + b` from pairs.
fn affine(pairs: &[(Vector2<f64>, Vector2<f64>)]) -> Option<(Matrix2<f64>, Vector2<f64>)> {
    if pairs.len() < 3 {
        return None;
    }
    let mut ata = Matrix3::zeros();
    let mut atb = SMatrix::<f64, 3, 2>::zeros();
    for (q, p) in pairs {
        let a = Vector3::new(q[0], q[1], 1.0);
        ata += a * a.transpose();
        atb += a * p.transpose();
    }
    let x = ata.try_inverse()? * atb;
    Some((
        Matrix2::new(x[(0, 0)], x[(1, 0)], x[(0, 1)], x[(1, 1)]),
        Vector2::new(x[(2, 0)], x[(2, 1)]),
    ))
}

/// The views the search tries: the board seen from either side (`mirror`), and from bearings
/// −50°..50° off its normal (`beta`, which foreshortens the layout and shifts each LED by its
/// depth offset).
fn views() -> impl Iterator<Item = (f64, f64)> {
    [1.0, -1.0]
        .into_iter()
        .flat_map(|m| (-5..=5).map(move |k| (m, f64::from(k) * 10f64.to_radians())))
}

/// The layout as seen from a view: horizontal `w cos β + depth sin β` (mirrored), height.
fn seen_layout(target: &Target, mirror: f64, beta: f64) -> Vec<Vector2<f64>> {
    target
        .layout
        .iter()
        .zip(&target.depth)
        .map(|(q, d)| Vector2::new(mirror * (q[0] * beta.cos() + d * beta.sin()), q[1]))
        .collect()
}

/// The similarity search (3. above).
fn search(
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    config: &VisionConfig,
) -> Option<Correspondence> {
    // Image points with "up" positive, in pixels.
    let img: Vec<Vector2<f64>> = blobs
        .iter()
        .map(|b| Vector2::new(b.centre[0], -b.centre[1]))
        .collect();
    let k = 4;
    let blob_nb = neighbours(&img, k);
    let min_spacing = {
        let l = &target.layout;
        let mut m = f64::MAX;
        for i in 0..l.len() {
            for j in 0..i {
                m = m.min((l[i] - l[j]).norm());
            }
        }
        m
    };
    let s_min = 0.5 * camera.fx / config.range_m.1;
    let s_max = 1.2 * camera.fx / config.range_m.0;
    let mut hypotheses: Vec<Hypothesis> = Vec::new();
    let mut best_score = 0usize;
    for (mirror, beta) in views() {
        let lay = seen_layout(target, mirror, beta);
        let led_nb = neighbours(&lay, k);
        for i in 0..img.len() {
            for &j in &blob_nb[i] {
                let di = img[j] - img[i];
                for a in 0..lay.len() {
                    for &b in &led_nb[a] {
                        let dl = lay[b] - lay[a];
                        let s = di.norm() / dl.norm();
                        if !(s_min..=s_max).contains(&s) {
                            continue;
                        }
                        let th = crate::sr_cdkf::wrap(di[1].atan2(di[0]) - dl[1].atan2(dl[0]));
                        if th.abs() > config.max_roll_rad {
                            continue;
                        }
                        let (c, sn) = (th.cos() * s, th.sin() * s);
                        let predict = |q: &Vector2<f64>| {
                            let d = q - lay[a];
                            img[i] + Vector2::new(c * d[0] - sn * d[1], sn * d[0] + c * d[1])
                        };
                        let gate = (0.3 * s * min_spacing).max(4.0);
                        // Score first (LEDs with a blob within the gate; no allocation), and
                        // assign only the hypotheses that may win.
                        let g2 = gate * gate;
                        let score = lay
                            .iter()
                            .filter(|q| {
                                let p = predict(q);
                                img.iter().any(|b| (b - p).norm_squared() <= g2)
                            })
                            .count();
                        if score < 4 || score + 2 < best_score {
                            continue;
                        }
                        best_score = best_score.max(score);
                        let predicted: Vec<Option<Vector2<f64>>> = lay
                            .iter()
                            .map(|q| {
                                let p = predict(q);
                                Some(Vector2::new(p[0], -p[1]))
                            })
                            .collect();
                        let (pairs, _) = predict_assign(&predicted, blobs, gate);
                        if pairs.len() >= 4 {
                            hypotheses.push((pairs.len(), (mirror, beta), pairs));
                        }
                    }
                }
            }
        }
    }
    hypotheses.sort_by_key(|h| std::cmp::Reverse(h.0));
    let mut best: Option<Correspondence> = None;
    let mut tried: Vec<Vec<(usize, usize)>> = Vec::new();
    for (_, (mirror, beta), pairs) in hypotheses.into_iter() {
        if tried.len() >= 24 {
            break;
        }
        if tried.contains(&pairs) {
            continue;
        }
        tried.push(pairs.clone());
        // Affine refinement from the layout, iterated.
        let lay = seen_layout(target, mirror, beta);
        let mut p = pairs;
        for _ in 0..3 {
            let fit: Vec<_> = p.iter().map(|&(l, b)| (lay[l], blobs[b].centre)).collect();
            let Some((m, t)) = affine(&fit) else { break };
            let predicted: Vec<Option<Vector2<f64>>> =
                lay.iter().map(|q| Some(m * q + t)).collect();
            let gate = (0.25
                * (m * Vector2::new(min_spacing, 0.0))
                    .norm()
                    .min((m * Vector2::new(0.0, min_spacing)).norm()))
            .max(3.0);
            p = predict_assign(&predicted, blobs, gate).0;
        }
        if let Some(c) = verify(camera, target, blobs, &p, Method::Search, None, config) {
            let full = c.pairs.len() == target.leds.len().min(blobs.len());
            if better(&c, best.as_ref()) {
                best = Some(c);
            }
            if full {
                break;
            }
        }
    }
    best
}

/// Tracking (1. above): each LED takes the nearest blob to its pixel predicted from `pose`,
/// then verification.
fn track(
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    pose: &Pose,
    config: &VisionConfig,
) -> Option<Correspondence> {
    let (pairs, _) = assign(camera, target, blobs, pose, config.tracking_gate_px);
    verify(
        camera,
        target,
        blobs,
        &pairs,
        Method::Tracking,
        Some(pose),
        config,
    )
}

/// Whether pixel `p` lies on `camera`'s sensor.
pub fn in_image(camera: &Camera, p: &Vector2<f64>) -> bool {
    p[0] >= 0.0
        && p[1] >= 0.0
        && p[0] <= f64::from(camera.width) - 1.0
        && p[1] <= f64::from(camera.height) - 1.0
}

/// A pose needs at least `min_leds` blobs.
fn enough_blobs(blobs: &[Blob], config: &VisionConfig) -> Result<(), VisionError> {
    if blobs.len() < config.min_leds {
        return Err(VisionError::TooFewBlobs {
            found: blobs.len(),
            needed: config.min_leds,
        });
    }
    Ok(())
}

/// Matches blobs to the target's LEDs and finds the camera pose.
pub fn correspond(
    camera: &Camera,
    target: &Target,
    blobs: &[Blob],
    prediction: Option<&Pose>,
    config: &VisionConfig,
) -> Result<Correspondence, VisionError> {
    enough_blobs(blobs, config)?;
    // A verified hypothesis has every LED whose reprojection has a blob: it is the answer.
    if let Some(c) = prediction.and_then(|pose| track(camera, target, blobs, pose, config)) {
        return Ok(c);
    }
    if blobs.len() == target.leds.len() {
        let mut by_v: Vec<usize> = (0..blobs.len()).collect();
        by_v.sort_by(|&a, &b| blobs[a].centre[1].total_cmp(&blobs[b].centre[1]));
        let mut by_z: Vec<usize> = (0..target.leds.len()).collect();
        by_z.sort_by(|&a, &b| {
            target.leds[b].position_m[2].total_cmp(&target.leds[a].position_m[2])
        });
        let pairs: Vec<(usize, usize)> = by_z.into_iter().zip(by_v).collect();
        if let Some(c) = verify(
            camera,
            target,
            blobs,
            &pairs,
            Method::SortByHeight,
            None,
            config,
        ) {
            return Ok(c);
        }
    }
    let found = if blobs.len() > config.max_search_blobs {
        // The most LED-like blobs, searched; the pairs then index the full list.
        let mut order: Vec<usize> = (0..blobs.len()).collect();
        order.sort_by(|&a, &b| {
            (blobs[b].repeatability, blobs[b].peak).cmp(&(blobs[a].repeatability, blobs[a].peak))
        });
        order.truncate(config.max_search_blobs);
        let subset: Vec<Blob> = order.iter().map(|&i| blobs[i]).collect();
        search(camera, target, &subset, config).and_then(|c| {
            // Re-verify against all blobs from the pose found.
            let (pairs, _) = assign(
                camera,
                target,
                blobs,
                &c.solution.pose,
                config.verify_gate_px,
            );
            verify(
                camera,
                target,
                blobs,
                &pairs,
                Method::Search,
                Some(&c.solution.pose),
                config,
            )
        })
    } else {
        search(camera, target, blobs, config)
    };
    found.ok_or(VisionError::NoCorrespondence {
        blobs: blobs.len(),
        best_leds: 0,
        best_rms_px: f64::INFINITY,
    })
}

/// A verified correspondence with one target of a set.
#[derive(Debug, Clone, PartialEq)]
pub struct Identified {
    /// The target's index in the set.
    pub target: usize,
    /// Its LEDs' correspondence (LED indices are the target's) and the pose.
    pub correspondence: Correspondence,
}

/// How many of `target`'s LEDs `pose` projects inside the image, in front of the camera.
pub fn leds_in_view(camera: &Camera, target: &Target, pose: &Pose) -> usize {
    target
        .leds
        .iter()
        .filter_map(|l| camera.project(&pose.to_camera(&l.position_m)))
        .filter(|p| in_image(camera, p))
        .count()
}

/// Of the targets' own correspondences with one frame's blobs — `(index, its LED count, its
/// correspondence)` in the set's order — the one the vision takes: the most LEDs, then the
/// lowest RMS. A match of `most` LEDs (no target can match more: the most LEDs of any target,
/// or of blobs) ends the choice; the later ones are not computed (the iterator is lazy).
pub fn choose(
    candidates: impl IntoIterator<Item = (usize, Option<Correspondence>)>,
    most: usize,
) -> Option<Identified> {
    let mut best: Option<Identified> = None;
    for (k, c) in candidates {
        let Some(c) = c else { continue };
        let full = c.pairs.len() >= most;
        if better(&c, best.as_ref().map(|b| &b.correspondence)) {
            best = Some(Identified {
                target: k,
                correspondence: c,
            });
        }
        if full {
            break;
        }
    }
    best
}

/// The most LEDs any target of `targets` can match with `blobs` blobs.
pub fn most_leds<'a>(targets: impl IntoIterator<Item = &'a Target>, blobs: usize) -> usize {
    targets
        .into_iter()
        .map(|t| t.leds.len())
        .max()
        .unwrap_or(0)
        .min(blobs)
}

/// Tracking over a set (1. of [`correspond_set`]): on target `last` from `pose`, then on every
/// other target `pose` puts at least `min_leds` LEDs of in the image, most first. `None` when
/// none verifies.
pub fn track_set(
    camera: &Camera,
    set: &TargetSet,
    blobs: &[Blob],
    last: usize,
    pose: &Pose,
    config: &VisionConfig,
) -> Option<Identified> {
    let mut order: Vec<(usize, usize)> = set
        .targets()
        .iter()
        .enumerate()
        .filter(|&(k, _)| k != last)
        .map(|(k, t)| (leds_in_view(camera, t, pose), k))
        .filter(|&(n, _)| n >= config.min_leds)
        .collect();
    order.sort_by_key(|&(n, k)| (std::cmp::Reverse(n), k));
    let first = set.get(last).map(|_| last);
    first
        .into_iter()
        .chain(order.into_iter().map(|(_, k)| k))
        .find_map(|k| {
            let c = track(camera, set.get(k)?, blobs, pose, config)?;
            Some(Identified {
                target: k,
                correspondence: c,
            })
        })
}

/// Matches blobs to the LEDs of one target of `set` and finds the camera pose (docs/targets.md):
/// 1. with a prediction (the camera's pose in the world and the target it last saw), tracking
///    ([`track_set`]): a hand-over needs no search;
/// 2. without one, or when tracking fails, every target's sort by height and search
///    ([`correspond`]); the one with most LEDs (then the lowest RMS) wins ([`choose`]).
///
/// Every hypothesis is verified against one target's LED model only: its PnP, reassignment and
/// tests use that target's LEDs and no other's. (A blob of another target is taken only where it
/// lies within the 3 px gate of one of this target's reprojected LEDs: two boards overlapping in
/// the image.) With a set of one this is [`correspond`].
pub fn correspond_set(
    camera: &Camera,
    set: &TargetSet,
    blobs: &[Blob],
    prediction: Option<(usize, &Pose)>,
    config: &VisionConfig,
) -> Result<Identified, VisionError> {
    enough_blobs(blobs, config)?;
    if let Some(id) =
        prediction.and_then(|(last, pose)| track_set(camera, set, blobs, last, pose, config))
    {
        return Ok(id);
    }
    choose(
        set.targets()
            .iter()
            .enumerate()
            .map(|(k, target)| (k, correspond(camera, target, blobs, None, config).ok())),
        most_leds(set.targets(), blobs.len()),
    )
    .ok_or(VisionError::NoCorrespondence {
        blobs: blobs.len(),
        best_leds: 0,
        best_rms_px: f64::INFINITY,
    })
}

/// Where the camera's rotation centre is and how the platform is mounted (docs/design.md §3.5–3.7):
/// until the calibration commands exist, an input with neutral defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// The rotation centre in the camera frame, m.
    pub rotation_centre_cam_m: Vector3<f64>,
    /// The platform's mounting offset in yaw, rad.
    pub yaw_offset_rad: f64,
    /// The similarity about the target the control-centre calibration fitted.
    pub correction: crate::calibration::VisionCorrection,
}

impl Default for Calibration {
    fn default() -> Self {
        Self {
            rotation_centre_cam_m: Vector3::zeros(),
            yaw_offset_rad: 0.0,
            correction: crate::calibration::VisionCorrection::default(),
        }
    }
}

/// The rotation centre's pose `[x, y, θ]` in the world with θ the AGV's yaw: the rotation
/// centre `Rᵀ(X_cen_cam − t)`, and the AGV's yaw = the optical axis's yaw − the platform
/// angle − the mounting offset; then the calibration's correction about the target's centre
/// `target_m` (world, m). With its covariance from the PnP covariance (and the platform angle's
/// variance).
pub fn rotation_centre_pose(
    solution: &PoseSolution,
    platform_rad: f64,
    platform_sd_rad: f64,
    calibration: &Calibration,
    target_m: &Vector2<f64>,
) -> (Vector3<f64>, Matrix3<f64>) {
    let f = |pose: &Pose| {
        let c = pose.r.inverse() * (calibration.rotation_centre_cam_m - pose.t);
        let yaw = crate::sr_cdkf::wrap(
            pose.optical_axis_yaw() - platform_rad - calibration.yaw_offset_rad,
        );
        Vector3::new(c[0], c[1], yaw)
    };
    let x = f(&solution.pose);
    let mut j = SMatrix::<f64, 3, 6>::zeros();
    let h = 1e-7;
    for k in 0..6 {
        let perturbed = |sign: f64| {
            let mut d = [0.0; 6];
            d[k] = sign * h;
            let rot = nalgebra::Rotation3::new(Vector3::new(d[0], d[1], d[2]));
            Pose {
                r: rot * solution.pose.r,
                t: solution.pose.t + Vector3::new(d[3], d[4], d[5]),
            }
        };
        let mut diff = f(&perturbed(1.0)) - f(&perturbed(-1.0));
        diff[2] = crate::sr_cdkf::wrap(diff[2]);
        j.set_column(k, &(diff / (2.0 * h)));
    }
    let mut cov = j * solution.cov * j.transpose();
    cov[(2, 2)] += platform_sd_rad * platform_sd_rad;
    calibration.correction.apply(&x, &cov, target_m)
}

/// Eq. 11 of the paper: the axes of its error ellipse (Fig. 11) at camera–target distance
/// `d_m` and view angle `alpha` (rad): (Q_x, Q_y) with the paper's constants, read as variances
/// in mm² (a fit to the paper's hardware; it falls to zero near 4.2 m).
pub fn eq11(d_m: f64, alpha: f64) -> (f64, f64) {
    let (s, c) = alpha.sin_cos();
    let qx = -0.05373 + 18.2 * (d_m - 12.29).exp() * ((10.0 * c).abs() + s.abs());
    let qy = -0.01638 + 1.095 * (d_m - 9.598).exp() * (c.abs() + (10.0 * s).abs());
    (qx, qy)
}

/// How much vision's error at camera–target distance `d_m` and view angle `alpha` (rad) is of
/// its error at 6 m head-on: factors for the ellipse's major semi-axis (along the line of
/// sight), its minor one, and yaw. Each axis is the larger of Eq. 11's standard deviation
/// and PnP's physics through the same 6 m value (depth ∝ d², lateral ∝ d): beyond 6 m Eq. 11's
/// exponential grows faster, nearer it falls faster (to zero at 4.2 m for Q_x, 5.4 m for Q_y)
/// and the physics holds. Yaw ∝ d. The one shape of vision's error in
/// the repository: the simulator's vision model and the fusion's vibration at distance
/// (`node::NodeConfig::vision_vibration_at_m`) both use it.
pub fn eq11_growth(d_m: f64, alpha: f64) -> (f64, f64, f64) {
    let (qx6, qy6) = eq11(6.0, 0.0);
    let (qx, qy) = eq11(d_m, alpha);
    let r = d_m / 6.0;
    let major = (qx.max(0.0) / qx6).sqrt().max(r * r);
    let minor = (qy.max(0.0) / qy6).sqrt().max(r);
    (major, minor, r)
}

/// The paper's Eq. 10 position covariance (m²) of a vision result: the Eq. 11 ellipse turned
/// by β ≈ α (`line_of_sight_rad`, the direction of the line of sight in the world). Where Eq. 11
/// gives less than 0.01 mm², 0.01 mm² is used.
pub fn paper_covariance(d_m: f64, alpha: f64, line_of_sight_rad: f64) -> Matrix2<f64> {
    let (qx, qy) = eq11(d_m, alpha);
    let r = nalgebra::Rotation2::new(line_of_sight_rad).into_inner();
    r * Matrix2::new(qx.max(0.01), 0.0, 0.0, qy.max(0.01)) * r.transpose() * 1e-6
}

/// The result of one image.
#[derive(Debug, Clone)]
pub struct Located {
    /// The blobs found.
    pub blobs: Vec<Blob>,
    /// The correspondence and pose.
    pub correspondence: Result<Correspondence, VisionError>,
    /// The index in the set of the target matched (0 with one target, or none matched).
    pub target: usize,
    /// Time of detection, correspondence (with its PnP) and the PnP alone, µs.
    pub timing_us: (f64, f64, f64),
}

/// Detects, matches and solves one image.
pub fn locate<P: Pixel>(
    camera: &Camera,
    target: &Target,
    image: &Image<'_, P>,
    prediction: Option<&Pose>,
    config: &VisionConfig,
) -> Located {
    timed_locate(
        camera,
        image,
        config,
        |blobs| correspond(camera, target, blobs, prediction, config).map(|c| (0, c)),
        |_| target,
    )
}

/// Detects, matches and solves one image against a set of targets ([`correspond_set`]).
pub fn locate_set<P: Pixel>(
    camera: &Camera,
    set: &TargetSet,
    image: &Image<'_, P>,
    prediction: Option<(usize, &Pose)>,
    config: &VisionConfig,
) -> Located {
    timed_locate(
        camera,
        image,
        config,
        |blobs| {
            correspond_set(camera, set, blobs, prediction, config)
                .map(|i| (i.target, i.correspondence))
        },
        |k| set.get(k).unwrap_or(&set.targets()[0]),
    )
}

fn timed_locate<'t, P: Pixel>(
    camera: &Camera,
    image: &Image<'_, P>,
    config: &VisionConfig,
    matcher: impl FnOnce(&[Blob]) -> Result<(usize, Correspondence), VisionError>,
    target_of: impl FnOnce(usize) -> &'t Target,
) -> Located {
    let t0 = Instant::now();
    let blobs = detect(image, &config.detector);
    let t1 = Instant::now();
    let matched = matcher(&blobs);
    let t2 = Instant::now();
    let (target, correspondence) = match matched {
        Ok((k, c)) => (k, Ok(c)),
        Err(e) => (0, Err(e)),
    };
    let pnp_us = match &correspondence {
        Ok(c) => {
            let t = Instant::now();
            let _ = pnp_on(camera, target_of(target), &blobs, &c.pairs, None);
            t.elapsed().as_secs_f64() * 1e6
        }
        Err(_) => 0.0,
    };
    Located {
        blobs,
        correspondence,
        target,
        timing_us: (
            (t1 - t0).as_secs_f64() * 1e6,
            (t2 - t1).as_secs_f64() * 1e6,
            pnp_us,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs_at(camera: &Camera, target: &Target, pose: &Pose, skip: &[usize]) -> Vec<Blob> {
        target
            .leds
            .iter()
            .enumerate()
            .filter(|(i, _)| !skip.contains(i))
            .map(|(_, l)| Blob {
                centre: camera.project(&pose.to_camera(&l.position_m)).unwrap(),
                pixels: 30,
                peak: 200,
                inertia_ratio: 1.0,
                repeatability: 5,
            })
            .collect()
    }

    fn view(d: f64, bearing: f64, roll: f64) -> Pose {
        let c = Vector3::new(d * bearing.cos(), d * bearing.sin(), 0.1);
        Pose::looking(c, bearing + std::f64::consts::PI, 0.0, roll)
    }

    #[test]
    fn the_papers_sort_works_upright_and_the_search_takes_over_with_roll_gaps_and_extras() {
        let camera = Camera::default();
        let target = Target::default();
        let truth = view(6.0, 0.2, 0.0);
        let blobs = blobs_at(&camera, &target, &truth, &[]);
        let c = correspond(&camera, &target, &blobs, None, &VisionConfig::default()).unwrap();
        assert_eq!(c.method, Method::SortByHeight);
        assert_eq!(c.pairs.len(), 16);
        // Rolled 12°, 8 LEDs missing, 4 spurious blobs: the search.
        let truth = view(8.0, -0.6, 12f64.to_radians());
        let mut blobs = blobs_at(&camera, &target, &truth, &[0, 3, 5, 6, 9, 10, 12, 15]);
        for k in 0..4 {
            let mut b = blobs[k];
            b.centre += Vector2::new(60.0 + 17.0 * k as f64, 90.0 - 31.0 * k as f64);
            blobs.push(b);
        }
        let c = correspond(&camera, &target, &blobs, None, &VisionConfig::default()).unwrap();
        assert_eq!(c.pairs.len(), 8, "{:?}", c.pairs);
        for &(led, blob) in &c.pairs {
            let want = camera
                .project(&truth.to_camera(&target.leds[led].position_m))
                .unwrap();
            assert!((blobs[blob].centre - want).norm() < 1e-6, "LED {led}");
        }
        assert!((c.solution.pose.camera_centre() - truth.camera_centre()).norm() < 1e-6);
        // Tracking from a prediction 1 cm and 0.05° off (a filter's prediction is better)
        // finds the same.
        let mut guess = truth;
        guess.t += Vector3::new(0.01, 0.0, 0.0);
        guess.r = nalgebra::Rotation3::from_euler_angles(0.0, 0.05f64.to_radians(), 0.0) * guess.r;
        let t = correspond(
            &camera,
            &target,
            &blobs,
            Some(&guess),
            &VisionConfig::default(),
        )
        .unwrap();
        assert_eq!(t.method, Method::Tracking);
        assert_eq!(t.pairs, c.pairs);
    }

    #[test]
    fn the_target_with_most_leds_wins_whatever_the_sizes_and_order() {
        let camera = Camera::default();
        let t1 = Target::default();
        // A 6-LED board listed first, 1.2 m beside the 16-LED one: both whole in the frame.
        let small = Target::new(
            "S".into(),
            t1.leds[..6]
                .iter()
                .map(|l| crate::target::Led {
                    id: l.id,
                    position_m: l.position_m + Vector3::new(0.0, -1.2, 0.0),
                })
                .collect(),
        )
        .unwrap();
        let set = TargetSet::new(vec![(5, small.clone()), (6, t1.clone())]).unwrap();
        let pose = Pose::looking(Vector3::new(6.0, -0.6, 0.1), std::f64::consts::PI, 0.0, 0.0);
        let mut blobs = blobs_at(&camera, &small, &pose, &[]);
        blobs.extend(blobs_at(&camera, &t1, &pose, &[]));
        let id = correspond_set(&camera, &set, &blobs, None, &VisionConfig::default()).unwrap();
        assert_eq!((id.target, id.correspondence.pairs.len()), (1, 16));
        // Every pair is a 16-LED board's LED on its own blob (its blobs come after the 6).
        assert!(id
            .correspondence
            .pairs
            .iter()
            .all(|&(led, blob)| blob == 6 + led));
        // Tracking from the pose on the small board keeps it (the platform's choice).
        let t = correspond_set(
            &camera,
            &set,
            &blobs,
            Some((0, &pose)),
            &VisionConfig::default(),
        )
        .unwrap();
        assert_eq!((t.target, t.correspondence.method), (0, Method::Tracking));
        assert!(t
            .correspondence
            .pairs
            .iter()
            .all(|&(led, blob)| blob == led));
    }

    #[test]
    fn a_frame_full_of_glare_is_searched_by_its_most_led_like_blobs() {
        let camera = Camera::default();
        let target = Target::default();
        let truth = view(7.0, 0.3, 0.1);
        let mut blobs = blobs_at(&camera, &target, &truth, &[]);
        // 150 glints, seen at fewer thresholds than the LEDs.
        for k in 0..150u32 {
            blobs.push(Blob {
                centre: Vector2::new(
                    100.0 + f64::from(k * 37 % 2300),
                    80.0 + f64::from(k * 53 % 1900),
                ),
                pixels: 20,
                peak: 250,
                inertia_ratio: 0.9,
                repeatability: 2,
            });
        }
        let c = correspond(&camera, &target, &blobs, None, &VisionConfig::default()).unwrap();
        assert_eq!(c.pairs.len(), 16);
        assert!((c.solution.pose.camera_centre() - truth.camera_centre()).norm() < 1e-6);
    }

    #[test]
    fn too_few_blobs_is_a_clear_error() {
        let camera = Camera::default();
        let target = Target::default();
        let blobs = blobs_at(
            &camera,
            &target,
            &view(6.0, 0.0, 0.0),
            &(0..11).collect::<Vec<_>>(),
        );
        let e = correspond(&camera, &target, &blobs, None, &VisionConfig::default()).unwrap_err();
        assert_eq!(
            e,
            VisionError::TooFewBlobs {
                found: 5,
                needed: 6
            }
        );
    }

    #[test]
    fn the_rotation_centre_and_yaw_follow_from_the_camera_pose() {
        let truth = view(6.0, 0.0, 0.0);
        let s = PoseSolution {
            pose: truth,
            rms_px: 0.0,
            cov: nalgebra::Matrix6::identity() * 1e-8,
            iterations: 0,
        };
        let cal = Calibration {
            rotation_centre_cam_m: Vector3::new(0.0, 0.0, -0.1),
            ..Calibration::default()
        };
        let origin = Vector2::zeros();
        // The platform turned 0.3 rad: the AGV faces 0.3 rad less than the camera.
        let (x, cov) = rotation_centre_pose(&s, 0.3, 1e-4, &cal, &origin);
        // 0.1 m behind the camera centre along its optical axis (−x): x = 6.1.
        assert!((x[0] - 6.1).abs() < 1e-9 && x[1].abs() < 1e-9, "{x}");
        assert!((crate::sr_cdkf::wrap(x[2] - (std::f64::consts::PI - 0.3))).abs() < 1e-9);
        assert!(cov[(2, 2)] > 1e-8 && cov.symmetric_eigenvalues().iter().all(|&v| v > 0.0));
        // The control-centre calibration's correction scales distances from the target's
        // centre and turns them about it.
        let scaled = Calibration {
            correction: crate::calibration::VisionCorrection {
                range_scale: 1.001,
                bearing_offset_rad: 1e-3,
            },
            ..cal
        };
        let (y, _) = rotation_centre_pose(&s, 0.3, 1e-4, &scaled, &Vector2::new(1.0, 0.0));
        let expect = Vector2::new(1.0, 0.0)
            + nalgebra::Rotation2::new(1e-3) * Vector2::new(5.1 * 1.001, 0.0);
        assert!(
            (y.fixed_rows::<2>(0) - expect).norm() < 1e-9 && y[2] == x[2],
            "{y}"
        );
    }
}

//! Frames of the LED target as the camera sees it through its 850 nm filter: black, with one
//! bright spot per visible LED. Seeded and deterministic; the truth of every spot is returned
//! with the frame, so that the vision library can be measured against it.
//!
//! The model (`docs/vision.md` has the table):
//! - Each LED's centre is projected with the camera model (distortion included). Its spot is a
//!   Gaussian whose σ² is the optics' blur (1.6 px, a lens focused for the 3.5–10 m range at
//!   850 nm) plus the LED's own image (a 5 mm diffuser, σ = diameter·f/d/4); the spot is
//!   integrated over each pixel's area (error functions), so the pixel values' centroid is the
//!   projected centre exactly: sub-pixel truth.
//! - The peak is 230 DN (the exposure is set so that the brightest LED does not saturate),
//!   varied per LED by ±10 % (LED and angle), times the dust attenuation.
//! - Sensor: a 5 MP global-shutter CMOS of the paper's class (onsemi PYTHON 5000 datasheet:
//!   10 ke⁻ full well, < 9 e⁻ read noise) at low gain with 8-bit output: 10 ke⁻ = 255 DN, so
//!   0.0255 DN per electron (shot noise) and 0.23 DN read noise; dark level 4 DN; 8-bit
//!   quantisation with saturation at 255.
//! - Vibration: all spots shifted together by a per-frame jitter (σ 0.1 px by default; the
//!   truth includes it, as it is where the LEDs really were imaged).
//! - Reflections: elongated mirror spots (dimmer, streaked) below the target; lamps: round
//!   spurious spots anywhere. Occlusion: LEDs left out.

use agvloc_fusion::camera::Camera;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::Target;
use nalgebra::Vector2;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, StandardUniform};

/// What to render besides the LEDs, and how.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderConfig {
    /// Seed of every random draw.
    pub seed: u64,
    /// Optics blur σ, px.
    pub optics_sigma_px: f64,
    /// LED diffuser diameter, m.
    pub led_diameter_m: f64,
    /// Nominal peak, DN.
    pub peak_dn: f64,
    /// Per-LED peak variation (uniform ±), relative.
    pub peak_variation: f64,
    /// Dust attenuation factor (1: clean).
    pub dust: f64,
    /// Dark level, DN.
    pub dark_dn: f64,
    /// Read noise σ, DN.
    pub read_noise_dn: f64,
    /// DN per electron (shot noise).
    pub gain_dn_per_e: f64,
    /// Vibration jitter σ of the whole image, px.
    pub jitter_px: f64,
    /// LED ids not visible.
    pub occluded: Vec<u32>,
    /// Reflections (streaked mirror spots) of this many LEDs.
    pub reflections: usize,
    /// Round spurious lights.
    pub lamps: usize,
    /// Sensor noise on every pixel (`false`: only around the spots, much faster; detection
    /// sees the same frame, as the dark pixels' noise is far below any threshold).
    pub noise_everywhere: bool,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            optics_sigma_px: 1.6,
            led_diameter_m: 0.005,
            peak_dn: 230.0,
            peak_variation: 0.1,
            dust: 1.0,
            dark_dn: 4.0,
            read_noise_dn: 0.23,
            gain_dn_per_e: 0.0255,
            jitter_px: 0.1,
            occluded: Vec::new(),
            reflections: 0,
            lamps: 0,
            noise_everywhere: true,
        }
    }
}

/// A rendered frame and its truth.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Mono8 pixels, row-major.
    pub pixels: Vec<u8>,
    /// Each visible LED: id and true image centre, px.
    pub leds: Vec<(u32, Vector2<f64>)>,
    /// For each of `leds`, the index of its target in the list rendered (0 with one target).
    pub led_targets: Vec<usize>,
    /// The spurious spots' centres, px.
    pub spurious: Vec<Vector2<f64>>,
}

fn phi(x: f64) -> f64 {
    0.5 * (1.0 + libm::erf(x / std::f64::consts::SQRT_2))
}

struct Spot {
    c: Vector2<f64>,
    sx: f64,
    sy: f64,
    peak: f64,
}

fn add_spot(signal: &mut [f64], w: usize, h: usize, s: &Spot) {
    spot_pixels(w, h, s, |i, v| signal[i] += v);
}

fn add_spot_sparse(
    signal: &mut std::collections::HashMap<usize, f64>,
    w: usize,
    h: usize,
    s: &Spot,
) {
    spot_pixels(w, h, s, |i, v| *signal.entry(i).or_insert(0.0) += v);
}

/// Calls `f(index, value)` for each pixel a spot covers (to 5σ).
fn spot_pixels(w: usize, h: usize, s: &Spot, mut f: impl FnMut(usize, f64)) {
    let r = 5.0 * s.sx.max(s.sy);
    let (x0, x1) = (
        (s.c[0] - r).floor().max(0.0) as usize,
        ((s.c[0] + r).ceil().max(0.0) as usize).min(w.saturating_sub(1)),
    );
    let (y0, y1) = (
        (s.c[1] - r).floor().max(0.0) as usize,
        ((s.c[1] + r).ceil().max(0.0) as usize).min(h.saturating_sub(1)),
    );
    if s.c[0] + r < 0.0 || s.c[1] + r < 0.0 || x0 > x1 || y0 > y1 {
        return;
    }
    // The peak of the continuous Gaussian; each pixel gets the integral over its area.
    let amp = s.peak * 2.0 * std::f64::consts::PI * s.sx * s.sy;
    let fx: Vec<f64> = (x0..=x1)
        .map(|x| phi((x as f64 + 0.5 - s.c[0]) / s.sx) - phi((x as f64 - 0.5 - s.c[0]) / s.sx))
        .collect();
    for y in y0..=y1 {
        let fy = phi((y as f64 + 0.5 - s.c[1]) / s.sy) - phi((y as f64 - 0.5 - s.c[1]) / s.sy);
        for (i, x) in (x0..=x1).enumerate() {
            f(y * w + x, amp * fx[i] * fy);
        }
    }
}

/// Renders the target seen from `pose` (world → camera).
pub fn render(camera: &Camera, target: &Target, pose: &Pose, config: &RenderConfig) -> Frame {
    render_targets(camera, &[target], pose, config)
}

/// Renders several targets seen from `pose` in one frame (a hall with more than one in view);
/// `config.occluded` hides those LED ids on every target. With one target this is [`render`].
pub fn render_targets(
    camera: &Camera,
    targets: &[&Target],
    pose: &Pose,
    config: &RenderConfig,
) -> Frame {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
    let jitter = Vector2::new(normal(), normal()) * config.jitter_px;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x5eed);
    let mut uniform = || -> f64 { StandardUniform.sample(&mut rng) };
    let mut spots = Vec::new();
    let mut leds = Vec::new();
    let mut led_targets = Vec::new();
    let mut visible = Vec::new();
    let all = targets
        .iter()
        .enumerate()
        .flat_map(|(k, t)| t.leds.iter().map(move |l| (k, l)));
    for (k, led) in all {
        let variation = 1.0 + config.peak_variation * (2.0 * uniform() - 1.0);
        let c = pose.to_camera(&led.position_m);
        let Some(p) = camera.project(&c) else {
            continue;
        };
        let p = p + jitter;
        if config.occluded.contains(&led.id) {
            continue;
        }
        let size = config.led_diameter_m * camera.fx / c[2] / 4.0;
        let sigma = (config.optics_sigma_px.powi(2) + size * size).sqrt();
        let inside = p[0] >= 0.0 && p[1] >= 0.0 && p[0] <= (w - 1) as f64 && p[1] <= (h - 1) as f64;
        if inside {
            leds.push((led.id, p));
            led_targets.push(k);
            visible.push((p, sigma));
        }
        spots.push(Spot {
            c: p,
            sx: sigma,
            sy: sigma,
            peak: config.peak_dn * variation * config.dust,
        });
    }
    let mut spurious = Vec::new();
    // Reflections: streaks below the target (a wet or polished floor), half as bright.
    let lowest = visible.iter().map(|(p, _)| p[1]).fold(0.0, f64::max);
    for k in 0..config.reflections.min(visible.len()) {
        let (p, s) = visible[(k * 7) % visible.len()];
        let c = Vector2::new(
            p[0] + 3.0 * (uniform() - 0.5),
            2.0 * lowest - p[1] + 40.0 + 30.0 * uniform(),
        );
        spurious.push(c);
        spots.push(Spot {
            c,
            sx: 3.5 * s,
            sy: 0.8 * s,
            peak: config.peak_dn * 0.5 * config.dust,
        });
    }
    for _ in 0..config.lamps {
        let c = Vector2::new(
            20.0 + uniform() * (w as f64 - 40.0),
            20.0 + uniform() * (h as f64 - 40.0),
        );
        spurious.push(c);
        spots.push(Spot {
            c,
            sx: 1.9,
            sy: 1.9,
            peak: config.peak_dn * (0.6 + 0.4 * uniform()),
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ 0x0015e);
    let mut pixel = |s: f64| {
        let n: f64 = StandardNormal.sample(&mut rng);
        let sd = (config.read_noise_dn.powi(2) + s * config.gain_dn_per_e).sqrt();
        (config.dark_dn + s + sd * n).round().clamp(0.0, 255.0) as u8
    };
    let pixels = if config.noise_everywhere {
        let mut signal = vec![0.0f64; w * h];
        for s in &spots {
            add_spot(&mut signal, w, h, s);
        }
        signal.iter().map(|&s| pixel(s)).collect()
    } else {
        // Only around the spots: the rest of the frame is the dark level (the read noise is a
        // fraction of a DN, far below any threshold, so detection sees the same frame).
        let mut out = vec![config.dark_dn.round() as u8; w * h];
        let mut signal = std::collections::HashMap::<usize, f64>::new();
        for s in &spots {
            add_spot_sparse(&mut signal, w, h, s);
        }
        let mut keys: Vec<usize> = signal.keys().copied().collect();
        keys.sort_unstable();
        for k in keys {
            out[k] = pixel(signal[&k]);
        }
        out
    };
    Frame {
        width: w,
        height: h,
        pixels,
        leds,
        led_targets,
        spurious,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn spots_land_where_the_camera_model_projects_and_the_seed_decides_the_noise() {
        let camera = Camera::default();
        let target = Target::default();
        let pose = Pose::looking(Vector3::new(6.0, 0.0, 0.0), std::f64::consts::PI, 0.0, 0.0);
        let c = RenderConfig {
            jitter_px: 0.0,
            ..RenderConfig::default()
        };
        let f = render(&camera, &target, &pose, &c);
        assert_eq!(f.leds.len(), 16);
        for (id, p) in &f.leds {
            let led = target.leds.iter().find(|l| l.id == *id).unwrap();
            let q = camera.project(&pose.to_camera(&led.position_m)).unwrap();
            assert!((p - q).norm() < 1e-12);
            // The brightest pixel is next to the centre.
            let (x, y) = (p[0].round() as usize, p[1].round() as usize);
            assert!(f.pixels[y * f.width + x] > 150, "{id}");
        }
        let again = render(&camera, &target, &pose, &c);
        assert_eq!(f.pixels, again.pixels);
        let other = render(
            &camera,
            &target,
            &pose,
            &RenderConfig {
                seed: 2,
                ..c.clone()
            },
        );
        assert_ne!(f.pixels, other.pixels);
        // Occluded LEDs are gone; reflections and lamps are reported.
        let busy = RenderConfig {
            occluded: vec![0, 5],
            reflections: 2,
            lamps: 3,
            ..c
        };
        let f = render(&camera, &target, &pose, &busy);
        assert_eq!(f.leds.len(), 14);
        assert_eq!(f.spurious.len(), 5);
    }
}

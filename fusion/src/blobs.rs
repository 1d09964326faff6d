//! LED blob detection (docs/design.md §3.1), with the paper's SimpleBlobDetector semantics as defaults:
//! thresholds 50..140 in steps of 15, detections closer than 4 px merged across thresholds, a
//! blob must be seen at 2 thresholds at least, with 16..60 pixels at a threshold to count
//! there. But the area is the pixel count above the threshold (OpenCV uses the contour's
//! polygon area, which loses small LEDs), the centre is the intensity-weighted centroid of the
//! blob's pixels above the local background (OpenCV uses binary moments), elongated blobs
//! (reflections, streaks) are rejected by their second moments, and each blob reports its area
//! and peak.
//!
//! The image is almost black: one pass over the frame finds the candidate pixels (at or above
//! the lowest threshold), and everything after is local to them. With a prediction, only
//! windows around the predicted LEDs are searched (ROI mode).

use nalgebra::Vector2;

/// A pixel type: 8 or 16 bits.
pub trait Pixel: Copy + Ord + Into<u32> + Send + Sync {
    /// The darkest value.
    const ZERO: Self;
    /// Bits per pixel (8 for Mono8, 16 for Mono16).
    const BITS: u32;
    /// `v` as a pixel value, saturating.
    fn saturate(v: u32) -> Self;
}
impl Pixel for u8 {
    const ZERO: Self = 0;
    const BITS: u32 = 8;
    fn saturate(v: u32) -> Self {
        v.min(u32::from(u8::MAX)) as u8
    }
}
impl Pixel for u16 {
    const ZERO: Self = 0;
    const BITS: u32 = 16;
    fn saturate(v: u32) -> Self {
        v.min(u32::from(u16::MAX)) as u16
    }
}

/// A borrowed grey image, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a, P: Pixel> {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Pixels, `width × height`.
    pub data: &'a [P],
}

/// The image's size does not match its pixels.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("image of {width}×{height} needs {} pixels, got {got}", width * height)]
pub struct SizeError {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Pixels given.
    pub got: usize,
}

impl<'a, P: Pixel> Image<'a, P> {
    /// An image view; checks the size.
    pub fn new(width: usize, height: usize, data: &'a [P]) -> Result<Self, SizeError> {
        if width.checked_mul(height) != Some(data.len()) {
            return Err(SizeError {
                width,
                height,
                got: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    fn at(&self, x: usize, y: usize) -> u32 {
        self.data[y * self.width + x].into()
    }
}

/// Settings of the detector (the paper's in pixel values of 8 bits; scale them for Mono16).
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// Thresholds, ascending.
    pub thresholds: Vec<u32>,
    /// Detections closer than this across thresholds are one blob, px.
    pub merge_distance_px: f64,
    /// Smallest pixel count at a threshold.
    pub min_pixels: usize,
    /// Largest pixel count at a threshold.
    pub max_pixels: usize,
    /// Thresholds a blob must be seen at.
    pub min_repeatability: usize,
    /// Smallest ratio of the minor to the major second moment (1 a disc, 0 a line).
    pub min_inertia_ratio: f64,
    /// Components larger than this at the lowest threshold are not LEDs (lamps, glare), px.
    pub max_component_pixels: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            thresholds: (0..7).map(|k| 50 + 15 * k).collect(),
            merge_distance_px: 4.0,
            min_pixels: 16,
            max_pixels: 60,
            min_repeatability: 2,
            min_inertia_ratio: 0.3,
            max_component_pixels: 4000,
        }
    }
}

impl DetectorConfig {
    /// The same settings for 16-bit pixels (values × 256).
    pub fn for_mono16(&self) -> Self {
        Self {
            thresholds: self.thresholds.iter().map(|t| t * 256).collect(),
            ..self.clone()
        }
    }
}

/// A detected blob.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Blob {
    /// Intensity-weighted centre (column u, row v), px; pixel centres at integers.
    pub centre: Vector2<f64>,
    /// Pixels at or above the lowest threshold.
    pub pixels: usize,
    /// Brightest pixel value.
    pub peak: u32,
    /// Minor / major second moment.
    pub inertia_ratio: f64,
    /// Thresholds it was seen at.
    pub repeatability: usize,
}

/// A rectangle of the image, [x0, x1) × [y0, y1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// First column.
    pub x0: usize,
    /// First row.
    pub y0: usize,
    /// One past the last column.
    pub x1: usize,
    /// One past the last row.
    pub y1: usize,
}

impl Window {
    /// A square of half-size `r` around `c`, clipped to `w × h`.
    pub fn around(c: Vector2<f64>, r: f64, w: usize, h: usize) -> Option<Self> {
        let (x0, x1) = ((c[0] - r).floor().max(0.0), (c[0] + r).ceil() + 1.0);
        let (y0, y1) = ((c[1] - r).floor().max(0.0), (c[1] + r).ceil() + 1.0);
        let win = Self {
            x0: x0 as usize,
            y0: y0 as usize,
            x1: (x1.max(0.0) as usize).min(w),
            y1: (y1.max(0.0) as usize).min(h),
        };
        (c.iter().all(|v| v.is_finite()) && win.x0 < win.x1 && win.y0 < win.y1).then_some(win)
    }
}

/// Pixel indices hashed by one multiplication (they are unique and well spread already).
#[derive(Debug, Default, Clone, Copy)]
struct IndexHasher(u64);

impl std::hash::Hasher for IndexHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 << 8 | u64::from(b)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_usize(&mut self, i: usize) {
        self.0 = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

type IndexHash = std::hash::BuildHasherDefault<IndexHasher>;

/// Detects the blobs of the whole frame.
pub fn detect<P: Pixel>(img: &Image<'_, P>, config: &DetectorConfig) -> Vec<Blob> {
    let full = Window {
        x0: 0,
        y0: 0,
        x1: img.width,
        y1: img.height,
    };
    detect_in(img, &[full], config)
}

/// Detects the blobs in windows only (ROI mode; blobs found twice in overlapping windows are
/// reported once).
pub fn detect_in<P: Pixel>(
    img: &Image<'_, P>,
    windows: &[Window],
    config: &DetectorConfig,
) -> Vec<Blob> {
    let Some(&t0) = config.thresholds.first() else {
        return Vec::new();
    };
    let t0p = P::saturate(t0);
    let mut seen: std::collections::HashSet<usize, IndexHash> =
        std::collections::HashSet::with_capacity_and_hasher(1024, IndexHash::default());
    let mut blobs = Vec::new();
    let mut stack = Vec::new();
    let mut component: Vec<(usize, usize, u32)> = Vec::new();
    for w in windows {
        let (x1, y1) = (w.x1.min(img.width), w.y1.min(img.height));
        for y in w.y0..y1 {
            let row = &img.data[y * img.width + w.x0..y * img.width + x1];
            // The pass over the frame: 64 pixels at a time, skipped unless one is bright.
            let mut x = 0;
            while x < row.len() {
                let end = (x + 64).min(row.len());
                let chunk = &row[x..end];
                if chunk.iter().fold(P::ZERO, |m, &p| m.max(p)) < t0p {
                    x = end;
                    continue;
                }
                for (k, &p) in chunk.iter().enumerate() {
                    let gx = w.x0 + x + k;
                    let idx = y * img.width + gx;
                    if p.into() < t0 || !seen.insert(idx) {
                        continue;
                    }
                    // Flood the component at the lowest threshold (4-connected).
                    component.clear();
                    stack.clear();
                    stack.push((gx, y));
                    let mut too_big = false;
                    while let Some((cx, cy)) = stack.pop() {
                        component.push((cx, cy, img.at(cx, cy)));
                        if component.len() > config.max_component_pixels {
                            too_big = true;
                        }
                        let mut visit = |nx: usize, ny: usize| {
                            let ni = ny * img.width + nx;
                            if img.at(nx, ny) >= t0 && seen.insert(ni) {
                                stack.push((nx, ny));
                            }
                        };
                        if cx > 0 {
                            visit(cx - 1, cy);
                        }
                        if cx + 1 < img.width {
                            visit(cx + 1, cy);
                        }
                        if cy > 0 {
                            visit(cx, cy - 1);
                        }
                        if cy + 1 < img.height {
                            visit(cx, cy + 1);
                        }
                    }
                    if !too_big {
                        analyse(img, &component, config, &mut blobs);
                    }
                }
                x = end;
            }
        }
    }
    blobs
}

/// One component at the lowest threshold → its blobs (usually one).
fn analyse<P: Pixel>(
    img: &Image<'_, P>,
    component: &[(usize, usize, u32)],
    config: &DetectorConfig,
    out: &mut Vec<Blob>,
) {
    // Detections per threshold: connected parts of the component above it.
    let mut detections: Vec<(Vector2<f64>, usize)> = Vec::new();
    let (mut bx0, mut by0, mut bx1, mut by1) = (usize::MAX, usize::MAX, 0, 0);
    for &(x, y, _) in component {
        bx0 = bx0.min(x);
        by0 = by0.min(y);
        bx1 = bx1.max(x);
        by1 = by1.max(y);
    }
    let bw = bx1 - bx0 + 1;
    let bh = by1 - by0 + 1;
    let mut local = vec![0u32; bw * bh];
    for &(x, y, v) in component {
        local[(y - by0) * bw + (x - bx0)] = v;
    }
    let mut mark = vec![false; bw * bh];
    let mut stack = Vec::new();
    for &t in &config.thresholds {
        mark.iter_mut().for_each(|m| *m = false);
        for start in 0..local.len() {
            if local[start] < t || mark[start] {
                continue;
            }
            let (mut n, mut sx, mut sy) = (0usize, 0.0, 0.0);
            mark[start] = true;
            stack.push(start);
            while let Some(i) = stack.pop() {
                let (x, y) = (i % bw, i / bw);
                n += 1;
                sx += x as f64;
                sy += y as f64;
                let mut visit = |j: usize| {
                    if local[j] >= t && !mark[j] {
                        mark[j] = true;
                        stack.push(j);
                    }
                };
                if x > 0 {
                    visit(i - 1);
                }
                if x + 1 < bw {
                    visit(i + 1);
                }
                if y > 0 {
                    visit(i - bw);
                }
                if y + 1 < bh {
                    visit(i + bw);
                }
            }
            if (config.min_pixels..=config.max_pixels).contains(&n) {
                let c = Vector2::new(bx0 as f64 + sx / n as f64, by0 as f64 + sy / n as f64);
                detections.push((c, 1));
            }
        }
    }
    // Merge detections across thresholds.
    let mut groups: Vec<(Vector2<f64>, usize)> = Vec::new();
    for (c, _) in detections {
        match groups
            .iter_mut()
            .find(|(g, n)| (g / *n as f64 - c).norm() < config.merge_distance_px)
        {
            Some((g, n)) => {
                *g += c;
                *n += 1;
            }
            None => groups.push((c, 1)),
        }
    }
    for (sum, n) in groups {
        if n < config.min_repeatability {
            continue;
        }
        let approx = sum / n as f64;
        if let Some(b) = centroid(img, component, approx, n) {
            if b.inertia_ratio >= config.min_inertia_ratio {
                out.push(b);
            }
        }
    }
}

/// The intensity-weighted centroid around `approx`: the component's pixels nearest this blob
/// and a 2-pixel ring beyond them (the tail of the spot below the threshold), weighted by
/// their value above the local background (the ring's median).
fn centroid<P: Pixel>(
    img: &Image<'_, P>,
    component: &[(usize, usize, u32)],
    approx: Vector2<f64>,
    repeatability: usize,
) -> Option<Blob> {
    // The blob's own pixels: those of the component within reach of its centre.
    let reach = 12.0f64;
    let own: Vec<&(usize, usize, u32)> = component
        .iter()
        .filter(|(x, y, _)| (Vector2::new(*x as f64, *y as f64) - approx).norm() <= reach)
        .collect();
    if own.is_empty() {
        return None;
    }
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    let mut peak = 0;
    for &&(x, y, v) in &own {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
        peak = peak.max(v);
    }
    let margin = 2;
    let (wx0, wy0) = (x0.saturating_sub(margin), y0.saturating_sub(margin));
    let (wx1, wy1) = (
        (x1 + margin).min(img.width - 1),
        (y1 + margin).min(img.height - 1),
    );
    // Background: the median of the window's border.
    let mut ring = Vec::new();
    for x in wx0..=wx1 {
        ring.push(img.at(x, wy0));
        ring.push(img.at(x, wy1));
    }
    for y in wy0 + 1..wy1 {
        ring.push(img.at(wx0, y));
        ring.push(img.at(wx1, y));
    }
    ring.sort_unstable();
    let bg = f64::from(ring[ring.len() / 2]);
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for y in wy0..=wy1 {
        for x in wx0..=wx1 {
            let w = (f64::from(img.at(x, y)) - bg).max(0.0);
            s += w;
            sx += w * x as f64;
            sy += w * y as f64;
        }
    }
    if s <= 0.0 {
        return None;
    }
    let (cx, cy) = (sx / s, sy / s);
    let (mut mxx, mut myy, mut mxy) = (0.0, 0.0, 0.0);
    for y in wy0..=wy1 {
        for x in wx0..=wx1 {
            let w = (f64::from(img.at(x, y)) - bg).max(0.0);
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            mxx += w * dx * dx;
            myy += w * dy * dy;
            mxy += w * dx * dy;
        }
    }
    let tr = mxx + myy;
    let det_term = ((mxx - myy).powi(2) + 4.0 * mxy * mxy).sqrt();
    let (major, minor) = ((tr + det_term) / 2.0, (tr - det_term) / 2.0);
    Some(Blob {
        centre: Vector2::new(cx, cy),
        pixels: own.len(),
        peak,
        inertia_ratio: if major > 0.0 { minor / major } else { 1.0 },
        repeatability,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A Gaussian spot of peak `a` and σ `s` at (cx, cy), sampled at pixel centres.
    fn spot(img: &mut [u8], w: usize, cx: f64, cy: f64, a: f64, sx: f64, sy: f64) {
        let h = img.len() / w;
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let v = a * (-(dx * dx) / (2.0 * sx * sx) - (dy * dy) / (2.0 * sy * sy)).exp();
                let p = &mut img[y * w + x];
                *p = (f64::from(*p) + v).round().min(255.0) as u8;
            }
        }
    }

    #[test]
    fn spots_are_found_at_their_centres_and_streaks_and_tiny_dots_are_not() {
        let (w, h) = (200, 120);
        let mut img = vec![3u8; w * h];
        spot(&mut img, w, 40.3, 50.7, 220.0, 2.0, 2.0);
        spot(&mut img, w, 120.25, 30.5, 180.0, 1.8, 1.8);
        // A streak (a reflection): elongated.
        spot(&mut img, w, 100.0, 90.0, 200.0, 7.0, 0.9);
        // A dot too small to be an LED.
        spot(&mut img, w, 170.0, 100.0, 200.0, 0.6, 0.6);
        let im = Image::new(w, h, &img).unwrap();
        let mut b = detect(&im, &DetectorConfig::default());
        b.sort_by(|a, b| a.centre[0].total_cmp(&b.centre[0]));
        assert_eq!(b.len(), 2, "{b:?}");
        assert!(
            (b[0].centre - Vector2::new(40.3, 50.7)).norm() < 0.05,
            "{:?}",
            b[0]
        );
        assert!(
            (b[1].centre - Vector2::new(120.25, 30.5)).norm() < 0.05,
            "{:?}",
            b[1]
        );
        assert!(b[0].peak >= 218 && b[0].pixels > 16);
        // ROI mode finds the same blob, and nothing outside its window.
        let win = Window::around(Vector2::new(41.0, 50.0), 10.0, w, h).unwrap();
        let r = detect_in(&im, &[win], &DetectorConfig::default());
        assert_eq!(r.len(), 1);
        assert_eq!(r[0].centre, b[0].centre);
    }

    proptest::proptest! {
        /// Any pixels (device data) give blobs inside the image with sane areas, never a panic.
        #[test]
        fn any_frame_is_handled(w in 1usize..40, data in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..1600)) {
            let h = data.len() / w;
            let img = Image::new(w, h, &data[..w * h]).unwrap();
            for b in detect(&img, &DetectorConfig::default()) {
                proptest::prop_assert!(b.centre[0] >= 0.0 && b.centre[0] <= (w - 1) as f64);
                proptest::prop_assert!(b.centre[1] >= 0.0 && b.centre[1] <= (h.max(1) - 1) as f64);
                proptest::prop_assert!(b.pixels >= 1 && b.inertia_ratio >= 0.0 && b.inertia_ratio <= 1.0 + 1e-9);
            }
        }
    }

    #[test]
    fn wrong_sizes_are_refused_and_16_bit_works() {
        assert!(Image::new(10, 10, &[0u8; 99]).is_err());
        let (w, h) = (64, 64);
        let mut img8 = vec![0u8; w * h];
        spot(&mut img8, w, 30.6, 31.2, 200.0, 2.0, 2.0);
        let img16: Vec<u16> = img8.iter().map(|&v| u16::from(v) * 256).collect();
        let b = detect(
            &Image::new(w, h, &img16).unwrap(),
            &DetectorConfig::default().for_mono16(),
        );
        assert_eq!(b.len(), 1);
        assert!((b[0].centre - Vector2::new(30.6, 31.2)).norm() < 0.05);
    }
}

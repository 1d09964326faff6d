//! One camera frame for the view: a small JPEG and what `agvloc locate --annotate` draws on it
//! (the blobs, their LED ids, the LEDs reprojected from the frame's own pose), as Foxglove
//! `ImageAnnotations` in the small image's pixels.
//!
//! The ids are the view's own match of that frame, from nothing, as `agvloc locate` finds them
//! (the vision node tracks from the last pose; on a good frame both agree).

use agvloc_bus::payload::{FrameHeader, PIXEL_FORMAT_MONO16, PIXEL_FORMAT_MONO8};
use agvloc_fusion::blobs::{detect, Image};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::target::TargetSet;
use agvloc_fusion::vision::{correspond_set, VisionConfig};
use foxglove::messages::{
    points_annotation, CircleAnnotation, Color, ImageAnnotations, Point2, PointsAnnotation,
    TextAnnotation,
};
use nalgebra::Vector2;

/// How the image is made small.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageOptions {
    /// The widest image sent, pixels: a frame is shrunk by a whole factor until it fits.
    pub max_width_px: u32,
    /// JPEG quality, 1–100.
    pub jpeg_quality: u8,
}

impl Default for ImageOptions {
    fn default() -> Self {
        Self {
            max_width_px: 640,
            jpeg_quality: 80,
        }
    }
}

/// A frame, made small and annotated.
#[derive(Debug, Clone)]
pub struct Annotated {
    /// The JPEG.
    pub jpeg: Vec<u8>,
    /// Its size, pixels.
    pub width: u32,
    /// Its height, pixels.
    pub height: u32,
    /// The shrink factor (sensor pixels per image pixel).
    pub factor: u32,
    /// The frame's window origin on the sensor, pixels.
    pub offset_px: [u32; 2],
    /// Blobs, LED ids and reprojected LEDs, in the small image's pixels (no timestamp yet).
    pub annotations: ImageAnnotations,
    /// Blobs found.
    pub blobs: usize,
    /// Blobs matched to LEDs.
    pub matched: usize,
}

/// Why a frame could not be shown.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    /// The header's size and the pixels disagree, or the format is unknown.
    #[error("camera/frame: {0}")]
    Frame(String),
    /// The encoder failed.
    #[error("JPEG: {0}")]
    Jpeg(String),
}

fn colour(r: f64, g: f64, b: f64) -> Option<Color> {
    Some(Color { r, g, b, a: 1.0 })
}

/// Shrinks, encodes and annotates one frame.
pub fn annotate(
    header: &FrameHeader,
    pixels: &[u8],
    camera: &Camera,
    targets: &TargetSet,
    options: &ImageOptions,
) -> Result<Annotated, ImageError> {
    let (w, h) = (header.width as usize, header.height as usize);
    match header.frame_bytes() {
        Some(n) if n == pixels.len() && w > 0 && h > 0 => {}
        Some(n) => {
            return Err(ImageError::Frame(format!(
                "{w}x{h} wants {n} pixel bytes, {} came",
                pixels.len()
            )))
        }
        None => {
            return Err(ImageError::Frame(format!(
                "pixel format 0x{:08x} is not Mono8 or Mono16",
                header.pixel_format
            )))
        }
    }
    // A whole factor that fits the width and keeps both sides within JPEG's 65535.
    let max_w = options.max_width_px.max(1) as usize;
    let factor = w.div_ceil(max_w).max(h.div_ceil(65_535)).max(1);
    let (sw, sh) = (w / factor, h / factor);
    if sw == 0 || sh == 0 {
        return Err(ImageError::Frame(format!(
            "{w}x{h} is too thin to show at {} px wide",
            options.max_width_px
        )));
    }
    let mut config = VisionConfig::default();
    let (grey, blobs) = match header.pixel_format {
        PIXEL_FORMAT_MONO8 => {
            let img = Image::new(w, h, pixels).map_err(|e| ImageError::Frame(e.to_string()))?;
            (pixels.to_vec(), detect(&img, &config.detector))
        }
        PIXEL_FORMAT_MONO16 => {
            let wide: Vec<u16> = pixels
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            config.detector = config.detector.for_mono16();
            let img = Image::new(w, h, &wide).map_err(|e| ImageError::Frame(e.to_string()))?;
            let blobs = detect(&img, &config.detector);
            (wide.iter().map(|v| (v >> 8) as u8).collect(), blobs)
        }
        other => {
            return Err(ImageError::Frame(format!(
                "pixel format 0x{other:08x} is not Mono8 or Mono16"
            )))
        }
    };
    let offset = Vector2::new(header.offset_x_px as f64, header.offset_y_px as f64);
    let blobs: Vec<_> = blobs
        .into_iter()
        .map(|mut b| {
            b.centre += offset;
            b
        })
        .collect();
    let identified = correspond_set(camera, targets, &blobs, None, &config).ok();
    let target = identified
        .as_ref()
        .and_then(|i| targets.get(i.target))
        .unwrap_or(&targets.targets()[0]);
    // With several targets an LED is named with its target's id: `3.12`.
    let prefix = match &identified {
        Some(i) if targets.len() > 1 => format!("{}.", targets.id(i.target)),
        _ => String::new(),
    };
    let matched = identified.map(|i| i.correspondence);

    let small = shrink(&grey, w, sw, sh, factor);
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(
        &mut jpeg,
        options.jpeg_quality.clamp(1, 100),
    )
    .encode(&small, sw as u32, sh as u32, image::ColorType::L8)
    .map_err(|e| ImageError::Jpeg(e.to_string()))?;

    // Sensor pixel (pixel centres at integers, as the detector reports them) → Foxglove's
    // annotation coordinates (the origin at the top-left corner of the top-left pixel, so a
    // pixel's centre at +0.5) in the small image.
    let f = factor as f64;
    let to_small = |p: &Vector2<f64>| Point2 {
        x: (p[0] - offset[0] + 0.5) / f,
        y: (p[1] - offset[1] + 0.5) / f,
    };
    let mut ann = ImageAnnotations::default();
    let mut ids = vec![None; blobs.len()];
    if let Some(c) = &matched {
        for &(led, blob) in &c.pairs {
            ids[blob] = Some(target.leds[led].id);
        }
    }
    let radius = (12.0 / f).max(4.0);
    for (b, id) in blobs.iter().zip(&ids) {
        let p = to_small(&b.centre);
        ann.circles.push(CircleAnnotation {
            position: Some(p),
            diameter: 2.0 * radius,
            thickness: 1.5,
            outline_color: if id.is_some() {
                colour(0.1, 0.9, 0.2)
            } else {
                colour(1.0, 0.85, 0.0)
            },
            ..Default::default()
        });
        if let Some(id) = id {
            ann.texts.push(TextAnnotation {
                position: Some(Point2 {
                    x: p.x + radius + 1.0,
                    y: p.y - radius - 1.0,
                }),
                text: format!("{prefix}{id}"),
                font_size: 12.0,
                text_color: colour(0.1, 0.9, 0.2),
                background_color: Some(Color {
                    r: 0.0,
                    g: 0.0,
                    b: 0.0,
                    a: 0.5,
                }),
                ..Default::default()
            });
        }
    }
    if let Some(c) = &matched {
        let mut cross = Vec::new();
        for l in &target.leds {
            if let Some(px) = camera.project(&c.solution.pose.to_camera(&l.position_m)) {
                let p = to_small(&px);
                let r = 3.0;
                cross.extend([
                    Point2 { x: p.x - r, y: p.y },
                    Point2 { x: p.x + r, y: p.y },
                    Point2 { x: p.x, y: p.y - r },
                    Point2 { x: p.x, y: p.y + r },
                ]);
            }
        }
        if !cross.is_empty() {
            ann.points.push(PointsAnnotation {
                r#type: points_annotation::Type::LineList as i32,
                points: cross,
                outline_color: colour(1.0, 0.1, 0.1),
                thickness: 1.0,
                ..Default::default()
            });
        }
    }
    Ok(Annotated {
        jpeg,
        width: sw as u32,
        height: sh as u32,
        factor: factor as u32,
        offset_px: [header.offset_x_px, header.offset_y_px],
        annotations: ann,
        blobs: blobs.len(),
        matched: matched.map_or(0, |c| c.pairs.len()),
    })
}

/// The mean of each `factor`×`factor` block (the bright LEDs stay visible as small spots).
fn shrink(grey: &[u8], w: usize, sw: usize, sh: usize, factor: usize) -> Vec<u8> {
    if factor == 1 {
        return grey[..sw * sh].to_vec();
    }
    let mut out = vec![0u8; sw * sh];
    let n = (factor * factor) as u32;
    for y in 0..sh {
        for x in 0..sw {
            let mut sum = 0u32;
            for dy in 0..factor {
                let row = (y * factor + dy) * w + x * factor;
                sum += grey[row..row + factor]
                    .iter()
                    .map(|&v| v as u32)
                    .sum::<u32>();
            }
            out[y * sw + x] = (sum / n) as u8;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_fusion::target::Target;

    #[test]
    fn a_frame_of_the_wrong_size_or_format_is_refused_with_why() {
        let mut h = FrameHeader {
            width: 4,
            height: 4,
            pixel_format: PIXEL_FORMAT_MONO8,
            ..Default::default()
        };
        let e = annotate(
            &h,
            &[0; 15],
            &Camera::default(),
            &TargetSet::single(Target::default()),
            &ImageOptions::default(),
        );
        assert!(
            matches!(e, Err(ImageError::Frame(ref m)) if m.contains("16")),
            "{e:?}"
        );
        h.pixel_format = 7;
        let e = annotate(
            &h,
            &[0; 16],
            &Camera::default(),
            &TargetSet::single(Target::default()),
            &ImageOptions::default(),
        );
        assert!(
            matches!(e, Err(ImageError::Frame(ref m)) if m.contains("0x00000007")),
            "{e:?}"
        );
    }

    #[test]
    fn a_thin_or_tall_frame_is_refused_or_shrunk_never_a_panic() {
        let opts = ImageOptions::default();
        for (w, h) in [(1000u32, 1u32), (2560, 3), (1, 1), (4, 70_000)] {
            let hd = FrameHeader {
                width: w,
                height: h,
                pixel_format: PIXEL_FORMAT_MONO8,
                ..Default::default()
            };
            let px = vec![0u8; (w * h) as usize];
            match annotate(
                &hd,
                &px,
                &Camera::default(),
                &TargetSet::single(Target::default()),
                &opts,
            ) {
                Ok(a) => {
                    assert!(a.width <= 640 && a.height <= 65_535 && a.width > 0 && a.height > 0)
                }
                Err(e) => assert!(e.to_string().contains("too thin"), "{w}x{h}: {e}"),
            }
        }
    }

    #[test]
    fn a_large_frame_is_shrunk_by_a_whole_factor_and_stays_a_jpeg() {
        let h = FrameHeader {
            width: 1280,
            height: 1024,
            pixel_format: PIXEL_FORMAT_MONO8,
            offset_x_px: 640,
            offset_y_px: 512,
            ..Default::default()
        };
        let mut px = vec![10u8; 1280 * 1024];
        // One bright 7×7 LED-like spot centred at window (100, 200), sensor (740, 712).
        for y in 197..204 {
            for x in 97..104 {
                px[y * 1280 + x] = 250;
            }
        }
        let a = annotate(
            &h,
            &px,
            &Camera::default(),
            &TargetSet::single(Target::default()),
            &ImageOptions::default(),
        )
        .unwrap();
        assert_eq!((a.width, a.height, a.factor), (640, 512, 2));
        assert_eq!(&a.jpeg[..2], &[0xff, 0xd8], "JPEG SOI");
        assert_eq!(a.blobs, 1);
        let c = &a.annotations.circles[0];
        let p = c.position.as_ref().unwrap();
        // Sensor 740 → window 100 → small (100 + 0.5) / 2 = 50.25 (Foxglove's origin at the
        // top-left pixel's corner).
        assert!(
            (p.x - 50.25).abs() < 0.01 && (p.y - 100.25).abs() < 0.01,
            "{p:?}"
        );
        let back = image::load_from_memory(&a.jpeg).unwrap();
        assert_eq!((back.width(), back.height()), (640, 512));
    }
}

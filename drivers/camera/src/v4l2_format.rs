//! V4L2 format negotiation without a device: which of the formats a V4L2 camera offers agvloc
//! takes, and how its buffers become packed frames. Pure functions, so that they are tested
//! here and the `v4l2` backend only talks to the device.

use crate::{PIXEL_FORMAT_MONO10, PIXEL_FORMAT_MONO12};
use agvloc_bus::payload::{PIXEL_FORMAT_MONO16, PIXEL_FORMAT_MONO8};

/// A V4L2 FourCC as its four bytes.
pub type FourCc = [u8; 4];

/// The V4L2 FourCCs agvloc reads and their PFNC codes: `GREY` (8 bit), `Y10 `, `Y12 `, `Y16 `
/// (little-endian in 16 bits).
pub const FORMATS: [(FourCc, u32); 4] = [
    (*b"GREY", PIXEL_FORMAT_MONO8),
    (*b"Y10 ", PIXEL_FORMAT_MONO10),
    (*b"Y12 ", PIXEL_FORMAT_MONO12),
    (*b"Y16 ", PIXEL_FORMAT_MONO16),
];

/// One format a device offers, with the frame sizes it offers in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Offer {
    /// Its FourCC.
    pub fourcc: FourCc,
    /// Discrete sizes, pixels (a stepwise range is given as its largest size).
    pub sizes: Vec<(u32, u32)>,
}

/// The format chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Choice {
    /// FourCC to set.
    pub fourcc: FourCc,
    /// PFNC code of the frames.
    pub pixel_format: u32,
    /// Size to set, pixels.
    pub width: u32,
    /// Size to set, pixels.
    pub height: u32,
}

fn name(f: &FourCc) -> String {
    String::from_utf8_lossy(f).trim_end().to_owned()
}

/// Chooses among `offers`: the pixel format asked (or the deepest monochrome one offered when
/// none is asked), at the size asked (or the largest offered). Colour-only devices and sizes not
/// offered are refused with what the device does offer.
pub fn negotiate(
    offers: &[Offer],
    want_format: Option<u32>,
    want_size: Option<(u32, u32)>,
) -> Result<Choice, String> {
    let offered = || {
        offers
            .iter()
            .map(|o| name(&o.fourcc))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mono: Vec<(&Offer, u32)> = offers
        .iter()
        .filter_map(|o| {
            FORMATS
                .iter()
                .find(|(f, _)| *f == o.fourcc)
                .map(|(_, code)| (o, *code))
        })
        .collect();
    let pick = match want_format {
        Some(code) => mono.iter().find(|(_, c)| *c == code).copied().ok_or_else(|| {
            format!(
                "the device does not offer {} (it offers: {})",
                crate::pixel_format_name(code).unwrap_or("that format"),
                offered()
            )
        })?,
        // Without a wish: 8 bits (the detector's native depth) if offered, else the deepest.
        None => mono
            .iter()
            .find(|(_, c)| *c == PIXEL_FORMAT_MONO8)
            .or_else(|| mono.last())
            .copied()
            .ok_or_else(|| {
                format!(
                    "the device offers no monochrome format agvloc reads (GREY, Y10, Y12, Y16); it offers: {}",
                    offered()
                )
            })?,
    };
    let (offer, code) = pick;
    let (width, height) = match want_size {
        Some(s) if offer.sizes.contains(&s) => s,
        Some((w, h)) => {
            return Err(format!(
                "the device offers {} at {}, not at {w}×{h}",
                name(&offer.fourcc),
                offer
                    .sizes
                    .iter()
                    .map(|(w, h)| format!("{w}×{h}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        }
        None => offer
            .sizes
            .iter()
            .copied()
            .max_by_key(|(w, h)| u64::from(*w) * u64::from(*h))
            .ok_or_else(|| format!("the device lists no sizes for {}", name(&offer.fourcc)))?,
    };
    Ok(Choice {
        fourcc: offer.fourcc,
        pixel_format: code,
        width,
        height,
    })
}

/// A buffer of `bytesused` bytes with rows `stride` bytes apart → packed rows of
/// `width × bytes_per_pixel`. Borrowed when already packed; `Err` when the buffer is short (a
/// frame cut off).
pub fn packed<'a>(
    buffer: &'a [u8],
    bytesused: usize,
    stride: usize,
    width: usize,
    height: usize,
    bytes_per_pixel: usize,
) -> Result<std::borrow::Cow<'a, [u8]>, String> {
    let row = width
        .checked_mul(bytes_per_pixel)
        .ok_or("frame row size overflows")?;
    let used = &buffer[..bytesused.min(buffer.len())];
    let stride = stride.max(row);
    let need = stride
        .checked_mul(height.saturating_sub(1))
        .and_then(|n| n.checked_add(row))
        .ok_or("frame size overflows")?;
    if used.len() < need {
        return Err(format!(
            "buffer holds {} bytes, a {width}×{height} frame needs {need}",
            used.len()
        ));
    }
    if stride == row {
        return Ok(std::borrow::Cow::Borrowed(&used[..row * height]));
    }
    let mut out = Vec::with_capacity(row * height);
    for y in 0..height {
        out.extend_from_slice(&used[y * stride..y * stride + row]);
    }
    Ok(std::borrow::Cow::Owned(out))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn offers() -> Vec<Offer> {
        vec![
            Offer {
                fourcc: *b"YUYV",
                sizes: vec![(1280, 720)],
            },
            Offer {
                fourcc: *b"GREY",
                sizes: vec![(640, 480), (2560, 2048)],
            },
            Offer {
                fourcc: *b"Y16 ",
                sizes: vec![(2560, 2048)],
            },
        ]
    }

    #[test]
    fn takes_mono8_at_the_largest_size_unless_told() {
        let c = negotiate(&offers(), None, None).unwrap();
        assert_eq!(&c.fourcc, b"GREY");
        assert_eq!((c.width, c.height), (2560, 2048));
        let c = negotiate(&offers(), Some(PIXEL_FORMAT_MONO16), Some((2560, 2048))).unwrap();
        assert_eq!((c.pixel_format, &c.fourcc), (PIXEL_FORMAT_MONO16, b"Y16 "));
        let c = negotiate(&offers(), None, Some((640, 480))).unwrap();
        assert_eq!((c.width, c.height), (640, 480));
    }

    #[test]
    fn refuses_what_the_device_does_not_offer_and_says_what_it_does() {
        let e = negotiate(&offers(), Some(PIXEL_FORMAT_MONO12), None).unwrap_err();
        assert!(e.contains("GREY, Y16"), "{e}");
        let e = negotiate(&offers(), None, Some((100, 100))).unwrap_err();
        assert!(e.contains("640×480"), "{e}");
        let colour = vec![Offer {
            fourcc: *b"MJPG",
            sizes: vec![(1920, 1080)],
        }];
        let e = negotiate(&colour, None, None).unwrap_err();
        assert!(e.contains("MJPG"), "{e}");
    }

    #[test]
    fn buffers_are_cut_to_bytesused_and_unpadded() {
        // 3×2 Mono8 with a stride of 4, 16 bytes mapped, 8 used.
        let buf = [1, 2, 3, 0, 4, 5, 6, 0, 9, 9, 9, 9, 9, 9, 9, 9];
        let p = packed(&buf, 8, 4, 3, 2, 1).unwrap();
        assert_eq!(&p[..], &[1, 2, 3, 4, 5, 6]);
        let p = packed(&buf, 6, 3, 3, 2, 1).unwrap();
        assert!(matches!(p, std::borrow::Cow::Borrowed(_)));
        assert_eq!(&p[..], &[1, 2, 3, 0, 4, 5]);
        assert!(packed(&buf, 5, 3, 3, 2, 1).is_err());
        assert!(packed(&buf, 8, 4, usize::MAX, 2, 2).is_err());
    }
}

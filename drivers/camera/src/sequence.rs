//! A folder of PNG/TIFF frames as a camera: at a rate (`--rate-hz`), or at the times of a
//! sidecar file `times.csv` in the folder, one line per frame: `FILE,T_US[,EXPOSURE_US]`
//! (a header line `file,t_us,…` is allowed; `T_US` from any origin, increasing).
//!
//! Frames are handed out when due on the host clock (or as fast as asked for), stamped with
//! their sequence time as the device time at mid-exposure. 8-bit grey images are Mono8, 16-bit
//! grey images Mono16; colour images are refused (the camera is monochrome behind an 850 nm
//! filter).

use crate::{
    file_err, Applied, Camera, CameraError, DeviceInfo, FileOptions, FrameMeta, Grab, Loans,
    Pixels, Roi, Settings,
};
use agvloc_bus::clock::Clock;
use agvloc_bus::payload::{PIXEL_FORMAT_MONO16, PIXEL_FORMAT_MONO8};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Hands out frames at their times: the first one at once, each next one when its time since
/// the first has passed on the host clock.
#[derive(Clone)]
pub struct Pacer {
    clock: Arc<dyn Clock>,
    fast: bool,
    start: Option<(u64, u64)>,
}

impl std::fmt::Debug for Pacer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pacer")
            .field("fast", &self.fast)
            .field("start", &self.start)
            .finish()
    }
}

impl Pacer {
    /// Whether a frame of sequence time `t_ns` is due already (never when `fast`, or before
    /// the first frame).
    pub fn is_due(&self, t_ns: u64) -> bool {
        match self.start {
            Some((t0, h0)) if !self.fast => {
                h0.saturating_add(t_ns.saturating_sub(t0)) <= self.clock.now_ns()
            }
            _ => false,
        }
    }

    /// A pacer on `clock`; `fast`: never wait.
    pub fn new(clock: Arc<dyn Clock>, fast: bool) -> Self {
        Self {
            clock,
            fast,
            start: None,
        }
    }

    /// Starts again (a looped sequence): the next frame is due at once.
    pub fn restart(&mut self) {
        self.start = None;
    }

    /// Waits until a frame of sequence time `t_ns` is due, or `timeout`. Returns whether it is.
    pub fn wait(&mut self, t_ns: u64, timeout: Duration) -> bool {
        if self.fast {
            return true;
        }
        let (t0, h0) = *self.start.get_or_insert((t_ns, self.clock.now_ns()));
        let due = h0.saturating_add(t_ns.saturating_sub(t0));
        let now = self.clock.now_ns();
        if due <= now {
            return true;
        }
        let wait = Duration::from_nanos(due - now);
        if wait > timeout {
            std::thread::sleep(timeout);
            return false;
        }
        std::thread::sleep(wait);
        true
    }

    /// The host time now.
    pub fn now_ns(&self) -> u64 {
        self.clock.now_ns()
    }
}

/// One frame of the sequence.
#[derive(Debug, Clone, PartialEq)]
struct Entry {
    path: PathBuf,
    t_ns: u64,
    exposure_us: Option<f64>,
}

/// A folder of images as a camera.
#[derive(Debug)]
pub struct ImageSequence {
    dir: PathBuf,
    entries: Vec<Entry>,
    next: usize,
    looped: bool,
    pacer: Pacer,
    /// The frame handed out last.
    pixels: Vec<u8>,
    exposure_us: f64,
    gain_db: f64,
    /// Times a looped sequence started again.
    laps: u64,
    period_ns: u64,
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "tif" | "tiff"))
}

/// Reads `times.csv`: `FILE,T_US[,EXPOSURE_US]` per line.
fn read_sidecar(dir: &Path, sidecar: &Path) -> Result<Vec<Entry>, CameraError> {
    let text = std::fs::read_to_string(sidecar).map_err(|e| file_err(sidecar, e.to_string()))?;
    let mut out: Vec<Entry> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        let at = |what: String| file_err(sidecar, format!("line {}: {what}", i + 1));
        if line.is_empty() || line.starts_with('#') || (i == 0 && line.starts_with("file")) {
            continue;
        }
        let parts: Vec<&str> = line.split(',').map(str::trim).collect();
        if !(2..=3).contains(&parts.len()) {
            return Err(at(format!("`{line}`: FILE,T_US[,EXPOSURE_US]")));
        }
        let t_us: f64 = parts[1]
            .parse()
            .map_err(|_| at(format!("time `{}` is not a number", parts[1])))?;
        if !(t_us.is_finite() && (0.0..1.8e16).contains(&t_us)) {
            return Err(at(format!(
                "time {t_us} µs must be finite, ≥ 0 and below 1.8e16"
            )));
        }
        let t_ns = (t_us * 1e3).round() as u64;
        if out.last().is_some_and(|e| e.t_ns >= t_ns) {
            return Err(at(format!("time {t_us} µs does not increase")));
        }
        let exposure_us = match parts.get(2).filter(|s| !s.is_empty()) {
            Some(s) => {
                let v: f64 = s
                    .parse()
                    .map_err(|_| at(format!("exposure `{s}` is not a number")))?;
                if !(v.is_finite() && v > 0.0) {
                    return Err(at(format!("exposure {v} µs must be finite and above 0")));
                }
                Some(v)
            }
            None => None,
        };
        let path = dir.join(parts[0]);
        if !path.is_file() {
            return Err(at(format!("{} does not exist", path.display())));
        }
        out.push(Entry {
            path,
            t_ns,
            exposure_us,
        });
    }
    Ok(out)
}

impl ImageSequence {
    /// The sequence time of entry `index` of the current lap (`index` may be one past the
    /// end: the first of the next lap, or never for a sequence that does not loop).
    fn time_of(&self, index: usize) -> u64 {
        let (index, laps) = if index >= self.entries.len() {
            if !self.looped {
                return u64::MAX;
            }
            (0, self.laps + 1)
        } else {
            (index, self.laps)
        };
        let span = self.entries[self.entries.len() - 1].t_ns - self.entries[0].t_ns;
        let lap_ns = laps.saturating_mul(span.saturating_add(self.period_ns));
        self.entries[index].t_ns.saturating_add(lap_ns)
    }

    /// The images of `dir`: with `times.csv`, at its times; otherwise in name order at
    /// `options.rate_hz`.
    pub fn open(
        dir: &Path,
        options: &FileOptions,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, CameraError> {
        if !dir.is_dir() {
            return Err(file_err(dir, "is not a folder of images"));
        }
        let sidecar = dir.join("times.csv");
        let entries = if sidecar.is_file() {
            read_sidecar(dir, &sidecar)?
        } else {
            let rate = options.rate_hz.ok_or_else(|| {
                file_err(
                    dir,
                    "has no times.csv: give the frame rate (--rate-hz) or the times (docs/camera.md)",
                )
            })?;
            if !(rate.is_finite() && rate > 0.0 && rate <= 10_000.0) {
                return Err(file_err(dir, format!("frame rate {rate} Hz: 0 to 10000")));
            }
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .map_err(|e| file_err(dir, e.to_string()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| is_image(p))
                .collect();
            files.sort();
            files
                .into_iter()
                .enumerate()
                .map(|(k, path)| Entry {
                    path,
                    t_ns: (k as f64 * 1e9 / rate).round() as u64,
                    exposure_us: None,
                })
                .collect()
        };
        if entries.is_empty() {
            return Err(file_err(dir, "holds no PNG or TIFF images"));
        }
        let period_ns = match entries.len() {
            1 => options.rate_hz.map_or(40_000_000, |r| (1e9 / r) as u64),
            n => (entries[n - 1].t_ns - entries[0].t_ns) / (n as u64 - 1),
        };
        Ok(Self {
            dir: dir.to_owned(),
            entries,
            next: 0,
            looped: options.looped,
            pacer: Pacer::new(clock, options.as_fast_as_possible),
            pixels: Vec::new(),
            exposure_us: 0.0,
            gain_db: 0.0,
            laps: 0,
            period_ns: period_ns.max(1),
        })
    }

    /// Frames in the sequence.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether it is empty (never: [`Self::open`] refuses an empty folder).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// Decodes a grey image file into Mono8 or Mono16 (little-endian) pixels.
pub fn decode_grey(path: &Path) -> Result<(u32, u32, u32, Vec<u8>), CameraError> {
    let img = image::open(path).map_err(|e| file_err(path, e.to_string()))?;
    let (w, h) = (img.width(), img.height());
    match img {
        image::DynamicImage::ImageLuma8(i) => Ok((w, h, PIXEL_FORMAT_MONO8, i.into_raw())),
        image::DynamicImage::ImageLuma16(i) => {
            let raw: Vec<u8> = i.into_raw().iter().flat_map(|v| v.to_le_bytes()).collect();
            Ok((w, h, PIXEL_FORMAT_MONO16, raw))
        }
        other => Err(file_err(
            path,
            format!(
                "is {:?}; the camera is monochrome: give 8- or 16-bit grey images",
                other.color()
            ),
        )),
    }
}

impl Camera for ImageSequence {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            id: format!("seq:{}", self.dir.display()),
            backend: "sequence".into(),
            vendor: "agvloc".into(),
            model: "image sequence".into(),
            serial: String::new(),
            firmware: String::new(),
            address: self.dir.display().to_string(),
            protocol: "file".into(),
        }
    }

    fn features(&mut self) -> Vec<(String, String)> {
        vec![
            ("Frames".into(), self.entries.len().to_string()),
            ("FramePeriodNs".into(), self.period_ns.to_string()),
            ("Looped".into(), self.looped.to_string()),
        ]
    }

    fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError> {
        s.validate().map_err(|e| file_err(&self.dir, e))?;
        let (w, h, format, _) = decode_grey(&self.entries[0].path)?;
        let mut a = Applied {
            pixel_format: format,
            pixel_format_name: crate::pixel_format_name(format).unwrap_or("?").into(),
            roi: Roi::full(w, h),
            sensor_width: w,
            sensor_height: h,
            exposure_us: self.entries[0].exposure_us.unwrap_or(0.0),
            gain_db: 0.0,
            frame_rate_hz: 1e9 / self.period_ns as f64,
            payload_bytes: (w as usize)
                * (h as usize)
                * crate::bytes_per_pixel(format).unwrap_or(1),
            ..Applied::default()
        };
        if s.pixel_format.is_some_and(|p| p != format) {
            a.warnings.push(format!(
                "pixel format: the images are {}",
                a.pixel_format_name
            ));
        }
        if s.roi.is_some_and(|r| r != a.roi) {
            a.warnings
                .push("sensor window: an image sequence is read whole".into());
        }
        for (what, v) in [
            ("exposure", s.exposure_us),
            ("gain", s.gain_db),
            ("frame rate", s.frame_rate_hz),
        ] {
            if v.is_some() {
                a.warnings
                    .push(format!("{what}: fixed by the recorded images"));
            }
        }
        self.exposure_us = a.exposure_us;
        self.gain_db = s.gain_db.unwrap_or(0.0);
        Ok(a)
    }

    fn start(&mut self, _loans: &mut dyn Loans) -> Result<(), CameraError> {
        self.next = 0;
        self.pacer.restart();
        Ok(())
    }

    fn next(&mut self, timeout: Duration, _loans: &mut dyn Loans) -> Result<Grab<'_>, CameraError> {
        if self.next >= self.entries.len() {
            if !self.looped {
                return Ok(Grab::End);
            }
            self.next = 0;
            self.laps += 1;
        }
        // A looped folder stands in for a live camera, which does not fall behind its own
        // clock: when frames are taken slower than they are due, those whose successor is
        // already due are dropped (a gap in the frame counter, as a camera's dropped frames),
        // so that every frame's time stays true. A folder played once gives every frame.
        while self.looped && self.pacer.is_due(self.time_of(self.next + 1)) {
            self.next += 1;
            if self.next >= self.entries.len() {
                if !self.looped {
                    return Ok(Grab::End);
                }
                self.next = 0;
                self.laps += 1;
            }
        }
        let e = self.entries[self.next].clone();
        let t_ns = self.time_of(self.next);
        if !self.pacer.wait(t_ns, timeout) {
            return Ok(Grab::Timeout);
        }
        let host_rx_ns = self.pacer.now_ns();
        self.next += 1;
        // A file that does not decode is one bad frame, not a lost camera.
        let (w, h, format, pixels) = match decode_grey(&e.path) {
            Ok(f) => f,
            Err(err) => {
                return Ok(Grab::Incomplete {
                    frame_id: self.next as u64,
                    reason: err.to_string(),
                })
            }
        };
        self.pixels = pixels;
        Ok(Grab::Frame(
            FrameMeta {
                device_ns: Some(t_ns),
                host_rx_ns,
                frame_id: self.next as u64 + self.laps * self.entries.len() as u64,
                roi: Roi::full(w, h),
                pixel_format: format,
                exposure_us: e.exposure_us.unwrap_or(self.exposure_us),
                gain_db: self.gain_db,
                mid_exposure: true,
            },
            Pixels::Borrowed(&self.pixels),
        ))
    }

    fn stop(&mut self) {}

    fn set_exposure_us(&mut self, _us: f64) -> Result<f64, CameraError> {
        Ok(self.exposure_us)
    }

    fn set_window(&mut self, _roi: Roi, _loans: &mut dyn Loans) -> Result<Roi, CameraError> {
        Err(CameraError::Unsupported(
            "an image sequence is read whole: no sensor window".into(),
        ))
    }
}

/// Writes a frame as a grey PNG (Mono8: 8-bit, Mono10/12/16: 16-bit), atomically (a temporary
/// file renamed into place), so that the folder is always one [`ImageSequence`] reads.
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    pixel_format: u32,
    pixels: &[u8],
) -> Result<(), CameraError> {
    let bad = |r: String| file_err(path, r);
    let tmp = path.with_extension(format!("png.{}.tmp", std::process::id()));
    let result = match crate::bytes_per_pixel(pixel_format) {
        Some(1) => image::GrayImage::from_raw(width, height, pixels.to_vec())
            .ok_or_else(|| bad("pixels do not fill the frame".into()))?
            .save_with_format(&tmp, image::ImageFormat::Png),
        Some(2) => {
            let v: Vec<u16> = pixels
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]))
                .collect();
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(width, height, v)
                .ok_or_else(|| bad("pixels do not fill the frame".into()))?
                .save_with_format(&tmp, image::ImageFormat::Png)
        }
        _ => {
            return Err(bad(format!(
                "pixel format 0x{pixel_format:08x} cannot be written"
            )))
        }
    };
    result
        .map_err(|e| e.to_string())
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| e.to_string()))
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            bad(e)
        })
}

/// Writes text to `path` atomically.
pub fn write_atomic(path: &Path, text: &str) -> Result<(), CameraError> {
    use std::io::Write as _;
    let tmp = path.with_extension(format!("{}.tmp", std::process::id()));
    let r = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(text.as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    r.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        file_err(path, e.to_string())
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::NoLoans;
    use agvloc_bus::clock::ManualClock;

    fn dir(tag: &str) -> crate::scratch::Scratch {
        crate::scratch::scratch_dir(&format!("seq-{tag}"))
    }

    fn write_grey(path: &Path, w: u32, h: u32, v: u8) {
        image::GrayImage::from_pixel(w, h, image::Luma([v]))
            .save(path)
            .unwrap();
    }

    #[test]
    fn plays_a_folder_at_its_sidecar_times_and_ends() {
        let d = dir("sidecar");
        for (k, name) in ["a.png", "b.tif", "c.png"].iter().enumerate() {
            write_grey(&d.join(name), 8, 4, 10 * k as u8);
        }
        std::fs::write(
            d.join("times.csv"),
            "file,t_us,exposure_us\na.png,1000,500\nb.tif,41000,400\nc.png,81000,300\n",
        )
        .unwrap();
        let clock = Arc::new(ManualClock::new(5));
        let mut s = ImageSequence::open(
            &d,
            &FileOptions {
                as_fast_as_possible: true,
                ..FileOptions::default()
            },
            clock,
        )
        .unwrap();
        let a = s.configure(&Settings::default()).unwrap();
        assert_eq!(
            (a.roi.width, a.roi.height, a.pixel_format),
            (8, 4, PIXEL_FORMAT_MONO8)
        );
        s.start(&mut NoLoans).unwrap();
        let mut got = Vec::new();
        loop {
            match s.next(Duration::from_millis(1), &mut NoLoans).unwrap() {
                Grab::Frame(m, p) => got.push((m.device_ns, m.exposure_us, p.bytes()[0])),
                Grab::End => break,
                _ => panic!("a file source neither times out when fast nor loses frames"),
            }
        }
        assert_eq!(
            got,
            vec![
                (Some(1_000_000), 500.0, 0),
                (Some(41_000_000), 400.0, 10),
                (Some(81_000_000), 300.0, 20)
            ]
        );
    }

    #[test]
    fn refuses_bad_folders_and_sidecars_with_the_line() {
        let d = dir("bad");
        assert!(
            ImageSequence::open(&d, &FileOptions::default(), Arc::new(ManualClock::new(0)))
                .unwrap_err()
                .to_string()
                .contains("--rate-hz")
        );
        write_grey(&d.join("a.png"), 4, 4, 1);
        std::fs::write(d.join("times.csv"), "a.png,10\na.png,5\n").unwrap();
        let e = ImageSequence::open(&d, &FileOptions::default(), Arc::new(ManualClock::new(0)))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 2") && e.contains("does not increase"),
            "{e}"
        );
        std::fs::write(d.join("times.csv"), "a.png,NaN\n").unwrap();
        assert!(
            ImageSequence::open(&d, &FileOptions::default(), Arc::new(ManualClock::new(0)))
                .is_err()
        );
        std::fs::write(d.join("times.csv"), "missing.png,1\n").unwrap();
        assert!(
            ImageSequence::open(&d, &FileOptions::default(), Arc::new(ManualClock::new(0)))
                .is_err()
        );
        let rgb = dir("rgb");
        image::RgbImage::new(4, 4).save(rgb.join("x.png")).unwrap();
        let mut s = ImageSequence::open(
            &rgb,
            &FileOptions {
                rate_hz: Some(10.0),
                ..FileOptions::default()
            },
            Arc::new(ManualClock::new(0)),
        )
        .unwrap();
        assert!(s
            .configure(&Settings::default())
            .unwrap_err()
            .to_string()
            .contains("monochrome"));
    }
}

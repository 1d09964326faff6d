//! V4L2 cameras (feature `v4l2`): mmap streaming through the `v4l` crate.
//!
//! The format is negotiated by [`crate::v4l2_format::negotiate`] among what the device lists;
//! each dequeued buffer is cut to its `bytesused` and unpadded to packed rows. **One copy
//! remains**: the kernel's mmap buffers are not in the bus's shared memory, so every frame is
//! copied once into `camera/frame` (measured in `docs/camera.md`). Timestamps are the driver's
//! (`CLOCK_MONOTONIC` at the start of the frame for most UVC and CSI drivers).

use crate::v4l2_format::{negotiate, packed, Offer};
use crate::{
    Applied, Camera, CameraError, DeviceInfo, FrameMeta, Grab, Loans, Pixels, Roi, Settings,
};
use agvloc_bus::clock::Clock;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use v4l::buffer::Type;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

/// `V4L2_CID_EXPOSURE_ABSOLUTE` (units of 100 µs).
const CID_EXPOSURE_ABSOLUTE: u32 = 0x009a_0902;
/// `V4L2_CID_GAIN`.
const CID_GAIN: u32 = 0x0098_0913;

/// The V4L2 capture device nodes that exist (/dev/video*).
pub fn list() -> Vec<DeviceInfo> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir("/dev") else {
        return out;
    };
    let mut paths: Vec<PathBuf> = dir
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("video"))
        })
        .collect();
    paths.sort();
    for p in paths {
        if let Ok(dev) = Device::with_path(&p) {
            if let Ok(caps) = dev.query_caps() {
                out.push(DeviceInfo {
                    id: format!("v4l2:{}", p.display()),
                    backend: "v4l2".into(),
                    vendor: caps.driver.clone(),
                    model: caps.card.clone(),
                    serial: String::new(),
                    firmware: format!("{}.{}.{}", caps.version.0, caps.version.1, caps.version.2),
                    address: caps.bus.clone(),
                    protocol: "V4L2".into(),
                });
            }
        }
    }
    out
}

/// A V4L2 camera.
pub struct V4l2Camera {
    path: PathBuf,
    device: Device,
    stream: Option<v4l::io::mmap::Stream<'static>>,
    clock: Arc<dyn Clock>,
    format: Option<(u32, u32, u32, usize)>,
    pixels: Vec<u8>,
    exposure_us: f64,
    previous_us: f64,
    settle_frames: u32,
    gain_db: f64,
}

fn dev_err(path: &Path, what: &str, e: std::io::Error) -> CameraError {
    CameraError::Device {
        device: path.display().to_string(),
        reason: format!("{what}: {e}"),
    }
}

impl V4l2Camera {
    /// Opens the device node.
    pub fn open(path: &Path, clock: Arc<dyn Clock>) -> Result<Self, CameraError> {
        let device = Device::with_path(path).map_err(|e| dev_err(path, "open", e))?;
        Ok(Self {
            path: path.to_owned(),
            device,
            stream: None,
            clock,
            format: None,
            pixels: Vec::new(),
            exposure_us: 0.0,
            previous_us: 0.0,
            settle_frames: 0,
            gain_db: 0.0,
        })
    }

    fn offers(&self) -> Result<Vec<Offer>, CameraError> {
        let formats = self
            .device
            .enum_formats()
            .map_err(|e| dev_err(&self.path, "formats", e))?;
        Ok(formats
            .iter()
            .map(|f| {
                let sizes = self
                    .device
                    .enum_framesizes(f.fourcc)
                    .unwrap_or_default()
                    .into_iter()
                    .flat_map(|s| match s.size {
                        v4l::framesize::FrameSizeEnum::Discrete(d) => vec![(d.width, d.height)],
                        v4l::framesize::FrameSizeEnum::Stepwise(s) => {
                            vec![(s.max_width, s.max_height)]
                        }
                    })
                    .collect();
                Offer {
                    fourcc: f.fourcc.repr,
                    sizes,
                }
            })
            .collect())
    }
}

impl Camera for V4l2Camera {
    fn info(&self) -> DeviceInfo {
        let caps = self.device.query_caps().ok();
        DeviceInfo {
            id: format!("v4l2:{}", self.path.display()),
            backend: "v4l2".into(),
            vendor: caps.as_ref().map(|c| c.driver.clone()).unwrap_or_default(),
            model: caps.as_ref().map(|c| c.card.clone()).unwrap_or_default(),
            serial: String::new(),
            firmware: caps
                .as_ref()
                .map(|c| format!("{}.{}.{}", c.version.0, c.version.1, c.version.2))
                .unwrap_or_default(),
            address: caps.map(|c| c.bus).unwrap_or_default(),
            protocol: "V4L2".into(),
        }
    }

    fn features(&mut self) -> Vec<(String, String)> {
        let mut out: Vec<(String, String)> = self
            .offers()
            .unwrap_or_default()
            .iter()
            .map(|o| {
                (
                    format!("Format {}", String::from_utf8_lossy(&o.fourcc).trim_end()),
                    o.sizes
                        .iter()
                        .map(|(w, h)| format!("{w}×{h}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                )
            })
            .collect();
        if let Ok(controls) = self.device.query_controls() {
            for c in controls {
                let v = self
                    .device
                    .control(c.id)
                    .map(|v| format!("{:?}", v.value))
                    .unwrap_or_default();
                out.push((c.name, v));
            }
        }
        out
    }

    fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError> {
        s.validate().map_err(|reason| CameraError::Feature {
            device: self.path.display().to_string(),
            feature: "settings".into(),
            reason,
        })?;
        let offers = self.offers()?;
        let size = s.roi.map(|r| (r.width, r.height));
        let choice =
            negotiate(&offers, s.pixel_format, size).map_err(|reason| CameraError::Feature {
                device: self.path.display().to_string(),
                feature: "format".into(),
                reason,
            })?;
        let want = v4l::Format::new(choice.width, choice.height, FourCC::new(&choice.fourcc));
        let got = self
            .device
            .set_format(&want)
            .map_err(|e| dev_err(&self.path, "set format", e))?;
        let bpp = crate::bytes_per_pixel(choice.pixel_format).unwrap_or(1);
        let mut a = Applied {
            pixel_format: choice.pixel_format,
            pixel_format_name: crate::pixel_format_name(choice.pixel_format)
                .unwrap_or("?")
                .into(),
            roi: Roi::full(got.width, got.height),
            sensor_width: got.width,
            sensor_height: got.height,
            payload_bytes: got.width as usize * got.height as usize * bpp,
            ..Applied::default()
        };
        if (got.width, got.height) != (choice.width, choice.height)
            || got.fourcc.repr != choice.fourcc
        {
            a.warnings.push(format!(
                "format: asked {}×{} {}, the device set {}×{} {}",
                choice.width,
                choice.height,
                String::from_utf8_lossy(&choice.fourcc),
                got.width,
                got.height,
                got.fourcc
            ));
        }
        if let Some(e) = s.exposure_us {
            let set = self.set_exposure_us(e)?;
            a.check("exposure (µs)", Some(e), set, 0.05);
        } else if let Ok(c) = self.device.control(CID_EXPOSURE_ABSOLUTE) {
            if let v4l::control::Value::Integer(units) = c.value {
                self.exposure_us = units as f64 * 100.0;
                self.previous_us = self.exposure_us;
            }
        }
        if let Some(g) = s.gain_db {
            let v = v4l::control::Control {
                id: CID_GAIN,
                value: v4l::control::Value::Integer(g.round() as i64),
            };
            if let Err(e) = self.device.set_control(v) {
                a.warnings.push(format!("gain: {e}"));
            } else {
                self.gain_db = g;
                a.warnings
                    .push("gain: V4L2's gain control is in the driver's own units, not dB".into());
            }
        }
        if s.frame_rate_hz.is_some() || s.trigger.is_some() || s.packet_size.is_some() {
            a.warnings.push(
                "frame rate, trigger and packet size are not set through V4L2 here: the driver's defaults stay".into(),
            );
        }
        a.exposure_us = self.exposure_us;
        a.gain_db = self.gain_db;
        self.format = Some((
            got.width,
            got.height,
            choice.pixel_format,
            got.stride as usize,
        ));
        Ok(a)
    }

    fn start(&mut self, _loans: &mut dyn Loans) -> Result<(), CameraError> {
        let mut stream = v4l::io::mmap::Stream::with_buffers(&self.device, Type::VideoCapture, 4)
            .map_err(|e| dev_err(&self.path, "mmap streaming", e))?;
        stream.set_timeout(Duration::from_millis(100));
        self.stream = Some(stream);
        Ok(())
    }

    fn next(&mut self, timeout: Duration, _loans: &mut dyn Loans) -> Result<Grab<'_>, CameraError> {
        let Some((w, h, format, stride)) = self.format else {
            return Err(CameraError::Device {
                device: self.path.display().to_string(),
                reason: "not configured".into(),
            });
        };
        let Some(stream) = self.stream.as_mut() else {
            return Err(CameraError::Device {
                device: self.path.display().to_string(),
                reason: "not streaming".into(),
            });
        };
        stream.set_timeout(
            timeout
                .max(Duration::from_millis(1))
                .min(Duration::from_secs(10)),
        );
        let (buf, meta) = match stream.next() {
            Ok(x) => x,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Ok(Grab::Timeout),
            Err(e) => return Err(dev_err(&self.path, "dequeue", e)),
        };
        let bpp = crate::bytes_per_pixel(format).unwrap_or(1);
        let frame = match packed(
            buf,
            meta.bytesused as usize,
            stride,
            w as usize,
            h as usize,
            bpp,
        ) {
            Ok(f) => f,
            Err(reason) => {
                return Ok(Grab::Incomplete {
                    frame_id: u64::from(meta.sequence),
                    reason,
                })
            }
        };
        self.pixels.clear();
        self.pixels.extend_from_slice(&frame);
        let t = meta.timestamp;
        let device_ns = (t.sec as i128 * 1_000_000_000 + t.usec as i128 * 1000).max(0) as u64;
        Ok(Grab::Frame(
            FrameMeta {
                device_ns: (device_ns > 0).then_some(device_ns),
                host_rx_ns: self.clock.now_ns(),
                frame_id: u64::from(meta.sequence) + 1,
                roi: Roi::full(w, h),
                pixel_format: format,
                exposure_us: if self.settle_frames > 0 {
                    self.settle_frames -= 1;
                    self.previous_us
                } else {
                    self.exposure_us
                },
                gain_db: self.gain_db,
                mid_exposure: false,
            },
            Pixels::Borrowed(&self.pixels),
        ))
    }

    fn stop(&mut self) {
        self.stream = None;
    }

    fn set_exposure_us(&mut self, us: f64) -> Result<f64, CameraError> {
        let units = (us / 100.0).round().max(1.0) as i64;
        self.device
            .set_control(v4l::control::Control {
                id: CID_EXPOSURE_ABSOLUTE,
                value: v4l::control::Value::Integer(units),
            })
            .map_err(|e| dev_err(&self.path, "exposure_absolute", e))?;
        self.previous_us = self.exposure_us;
        self.exposure_us = units as f64 * 100.0;
        // Drivers apply it at the next frame or the one after.
        self.settle_frames = 2;
        Ok(self.exposure_us)
    }

    fn set_window(&mut self, _roi: Roi, _loans: &mut dyn Loans) -> Result<Roi, CameraError> {
        Err(CameraError::Unsupported(format!(
            "{}: V4L2 has no standard sensor window; use the camera's full frame",
            self.path.display()
        )))
    }
}

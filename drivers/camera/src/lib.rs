//! agvloc's camera drivers (`docs/camera.md`): one interface, [`Camera`], over
//!
//! - GenICam cameras (GigE Vision, USB3 Vision) through libaravis — feature `aravis`;
//! - V4L2 cameras (mmap streaming) — feature `v4l2`;
//! - a folder of PNG/TIFF images, at a rate or at the times of a sidecar file ([`sequence`]);
//! - recorded `camera/frame` messages of an MCAP file ([`replay`]).
//!
//! A backend hands out frames with the device's own timestamp and the host time they were
//! received; [`node::CameraNode`] maps the device clock onto the host clock, stamps each frame
//! at mid-exposure, counts incomplete, dropped and late frames, runs the exposure controller
//! ([`exposure`]) and the sensor window ([`window`]), and reopens a lost camera with backoff.
//!
//! **Zero copy.** A backend that can write frames straight into shared memory (Aravis: its
//! stream buffers are loaned bus samples) takes its buffers from a [`Loans`] source and returns
//! [`Pixels::Loaned`]; the node sends the loan as the `camera/frame` message. Others return
//! borrowed pixels, which the node copies once into the bus.
#![deny(unsafe_code)]

pub mod exposure;
pub mod node;
pub mod replay;
pub mod sequence;
pub mod v4l2_format;
pub mod window;

#[cfg(feature = "aravis")]
pub mod gige;
#[cfg(feature = "v4l2")]
pub mod v4l2;

use agvloc_bus::payload::{PIXEL_FORMAT_MONO16, PIXEL_FORMAT_MONO8};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Duration;

/// The shared-memory frame a zero-copy backend writes into.
pub type Loan =
    agvloc_bus::SliceLoan<agvloc_bus::ipc::Service, agvloc_bus::topic::CameraFrameTopic>;
/// A loan the camera has written: the frame, in place in shared memory.
pub type WrittenFrame =
    agvloc_bus::WrittenLoan<agvloc_bus::ipc::Service, agvloc_bus::topic::CameraFrameTopic>;

/// GenICam PFNC code of Mono10 (16-bit container, little-endian).
pub const PIXEL_FORMAT_MONO10: u32 = 0x0110_0003;
/// GenICam PFNC code of Mono12 (16-bit container, little-endian).
pub const PIXEL_FORMAT_MONO12: u32 = 0x0110_0005;

/// What went wrong with a camera. Each says which device and what.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// No device matches the id.
    #[error("no camera `{0}` (agvloc camera list shows the cameras found)")]
    NotFound(String),
    /// The device could not be opened or talked to.
    #[error("camera `{device}`: {reason}")]
    Device {
        /// The device.
        device: String,
        /// What failed.
        reason: String,
    },
    /// A setting the device refused or cannot have.
    #[error("camera `{device}`: {feature}: {reason}")]
    Feature {
        /// The device.
        device: String,
        /// The GenICam feature (or setting).
        feature: String,
        /// Why.
        reason: String,
    },
    /// A backend that this build does not have.
    #[error("{0}")]
    Unsupported(String),
    /// A file of an image sequence or a recording.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The bus refused a frame.
    #[error(transparent)]
    Bus(#[from] agvloc_bus::BusError),
}

/// An error about a file of the file backends.
pub(crate) fn file_err(path: &std::path::Path, reason: impl Into<String>) -> CameraError {
    CameraError::File {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

/// A camera found by [`list`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DeviceInfo {
    /// The id to open it by (`--device`).
    pub id: String,
    /// The backend: `aravis`, `v4l2`, `sequence`, `replay`.
    pub backend: String,
    /// Vendor.
    pub vendor: String,
    /// Model.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// Firmware / device version.
    pub firmware: String,
    /// Address (IP address, USB path, file path).
    pub address: String,
    /// Protocol (GigEVision, USB3Vision, V4L2, file).
    pub protocol: String,
}

/// A sensor window: the rectangle of the sensor read out, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct Roi {
    /// First column.
    pub x: u32,
    /// First row.
    pub y: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
}

impl Roi {
    /// The whole sensor.
    pub fn full(width: u32, height: u32) -> Self {
        Self {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    /// Parses `X,Y,WIDTH,HEIGHT`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let v: Vec<u32> = s
            .split(',')
            .map(|p| p.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|_| format!("window `{s}`: X,Y,WIDTH,HEIGHT in whole pixels"))?;
        match v[..] {
            [x, y, width, height] if width > 0 && height > 0 => Ok(Self {
                x,
                y,
                width,
                height,
            }),
            _ => Err(format!(
                "window `{s}`: X,Y,WIDTH,HEIGHT with WIDTH and HEIGHT above 0"
            )),
        }
    }

    /// Whether the window lies within a `w`×`h` sensor.
    pub fn within(&self, w: u32, h: u32) -> bool {
        u64::from(self.x) + u64::from(self.width) <= u64::from(w)
            && u64::from(self.y) + u64::from(self.height) <= u64::from(h)
    }
}

/// How frames are started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// Free running at the frame rate.
    #[default]
    FreeRun,
    /// A hardware trigger on Line1 (e.g. from the IMU's sync output).
    Line1,
    /// A software trigger per frame.
    Software,
}

impl std::str::FromStr for Trigger {
    type Err = String;
    /// `free-run` (or `freerun`, `off`), `line1` or `software`, in any case.
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "free-run" | "freerun" | "off" => Ok(Self::FreeRun),
            "line1" => Ok(Self::Line1),
            "software" => Ok(Self::Software),
            _ => Err(format!("trigger `{s}`: free-run, line1 or software")),
        }
    }
}

/// What to set on a camera ([`Camera::configure`]); `None` leaves the device's value.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Settings {
    /// PFNC pixel format (Mono8; Mono10/12/16 where offered).
    pub pixel_format: Option<u32>,
    /// The sensor window.
    pub roi: Option<Roi>,
    /// Exposure time, µs.
    pub exposure_us: Option<f64>,
    /// Analogue gain, dB.
    pub gain_db: Option<f64>,
    /// Frame rate, Hz (free running).
    pub frame_rate_hz: Option<f64>,
    /// Trigger.
    pub trigger: Option<Trigger>,
    /// GigE Vision packet size, bytes (`None`: negotiated with the device).
    pub packet_size: Option<u32>,
    /// Receive socket buffer, bytes (GigE Vision).
    pub socket_buffer_bytes: Option<u32>,
}

impl Settings {
    /// Checks every value for sense before anything is sent to a device.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |v: Option<f64>, what: &str, max: f64| match v {
            Some(x) if !(x.is_finite() && x > 0.0 && x <= max) => Err(format!(
                "{what} must be a finite number above 0 and at most {max}, not {x}"
            )),
            _ => Ok(()),
        };
        positive(self.exposure_us, "exposure (µs)", 10_000_000.0)?;
        positive(self.frame_rate_hz, "frame rate (Hz)", 10_000.0)?;
        if let Some(g) = self.gain_db {
            if !(g.is_finite() && (-20.0..=60.0).contains(&g)) {
                return Err(format!("gain must be between -20 and 60 dB, not {g}"));
            }
        }
        if let Some(p) = self.pixel_format {
            if pixel_format_name(p).is_none() {
                return Err(format!(
                    "pixel format 0x{p:08x}: agvloc reads Mono8, Mono10, Mono12 and Mono16"
                ));
            }
        }
        if let Some(p) = self.packet_size {
            if !(576..=16_384).contains(&p) {
                return Err(format!(
                    "packet size must be between 576 and 16384 bytes, not {p}"
                ));
            }
        }
        if let Some(b) = self.socket_buffer_bytes {
            if !(65_536..=1 << 30).contains(&b) {
                return Err(format!(
                    "socket buffer must be between 64 KiB and 1 GiB, not {b} bytes"
                ));
            }
        }
        Ok(())
    }
}

/// What a device accepted ([`Camera::configure`]): the values read back, and a warning for
/// each one that differs from what was asked.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Applied {
    /// PFNC pixel format.
    pub pixel_format: u32,
    /// Its name.
    pub pixel_format_name: String,
    /// The sensor window.
    pub roi: Roi,
    /// The sensor's size, pixels.
    pub sensor_width: u32,
    /// The sensor's size, pixels.
    pub sensor_height: u32,
    /// Exposure, µs.
    pub exposure_us: f64,
    /// Gain, dB.
    pub gain_db: f64,
    /// Frame rate, Hz (0 when unknown).
    pub frame_rate_hz: f64,
    /// Trigger.
    pub trigger: Trigger,
    /// Packet size, bytes (GigE Vision; 0 otherwise).
    pub packet_size: u32,
    /// Bytes per frame.
    pub payload_bytes: usize,
    /// What differs from what was asked.
    pub warnings: Vec<String>,
}

impl Applied {
    /// Adds a warning when `got` differs from `want` by more than `tol` (relative).
    pub fn check(&mut self, what: &str, want: Option<f64>, got: f64, tol: f64) {
        if let Some(w) = want {
            if (got - w).abs() > tol * w.abs().max(1e-9) {
                self.warnings
                    .push(format!("{what}: asked {w}, the device set {got}"));
            }
        }
    }
}

/// The name of a PFNC pixel format agvloc reads, or `None`.
pub fn pixel_format_name(code: u32) -> Option<&'static str> {
    match code {
        PIXEL_FORMAT_MONO8 => Some("Mono8"),
        PIXEL_FORMAT_MONO10 => Some("Mono10"),
        PIXEL_FORMAT_MONO12 => Some("Mono12"),
        PIXEL_FORMAT_MONO16 => Some("Mono16"),
        _ => None,
    }
}

/// The PFNC code of a pixel format by name (`Mono8`, `mono16`, …).
pub fn pixel_format_code(name: &str) -> Option<u32> {
    match name.to_ascii_lowercase().as_str() {
        "mono8" => Some(PIXEL_FORMAT_MONO8),
        "mono10" => Some(PIXEL_FORMAT_MONO10),
        "mono12" => Some(PIXEL_FORMAT_MONO12),
        "mono16" => Some(PIXEL_FORMAT_MONO16),
        _ => None,
    }
}

/// A frame's pixels as they are published: Mono10/12 widened to full-scale Mono16 (a copy),
/// others as they are. Returns the published format and the pixels.
pub fn published_pixels(format: u32, bytes: &[u8]) -> (u32, std::borrow::Cow<'_, [u8]>) {
    match format {
        PIXEL_FORMAT_MONO10 => (PIXEL_FORMAT_MONO16, node::widen(bytes, 6).into()),
        PIXEL_FORMAT_MONO12 => (PIXEL_FORMAT_MONO16, node::widen(bytes, 4).into()),
        f => (f, bytes.into()),
    }
}

/// Bytes per pixel of a format agvloc reads.
pub fn bytes_per_pixel(code: u32) -> Option<usize> {
    match code {
        PIXEL_FORMAT_MONO8 => Some(1),
        PIXEL_FORMAT_MONO10 | PIXEL_FORMAT_MONO12 | PIXEL_FORMAT_MONO16 => Some(2),
        _ => None,
    }
}

/// One frame as the device gave it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FrameMeta {
    /// The device's timestamp of the frame (start of exposure where the device says so), ns of
    /// the device's clock; `None` when the device has none.
    pub device_ns: Option<u64>,
    /// When the host received the frame, host monotonic ns.
    pub host_rx_ns: u64,
    /// The device's frame counter (0 when it has none).
    pub frame_id: u64,
    /// The window the frame was read from.
    pub roi: Roi,
    /// PFNC pixel format.
    pub pixel_format: u32,
    /// Exposure, µs.
    pub exposure_us: f64,
    /// Gain, dB.
    pub gain_db: f64,
    /// Whether `device_ns` is already the mid-exposure (recorded frames); otherwise the node
    /// places the exposure before the data's arrival (`docs/camera.md`, times).
    pub mid_exposure: bool,
}

/// A frame's pixels.
pub enum Pixels<'a> {
    /// Pixels the backend holds (copied once into the bus).
    Borrowed(&'a [u8]),
    /// Pixels already in a loaned bus sample (sent as they are: no copy).
    Loaned(WrittenFrame),
}

impl Pixels<'_> {
    /// The bytes.
    pub fn bytes(&self) -> &[u8] {
        match self {
            Pixels::Borrowed(b) => b,
            Pixels::Loaned(l) => l.bytes(),
        }
    }
}

/// What [`Camera::next`] gave.
pub enum Grab<'a> {
    /// A complete frame.
    Frame(FrameMeta, Pixels<'a>),
    /// A frame that arrived incomplete (lost packets, a timeout in the transfer): not usable.
    Incomplete {
        /// Its frame counter.
        frame_id: u64,
        /// Why (the device's buffer status).
        reason: String,
    },
    /// Nothing within the timeout.
    Timeout,
    /// The source has no more frames (end of a sequence or a recording).
    End,
}

/// Where a zero-copy backend takes the memory its frames are written into.
pub trait Loans {
    /// A loan of `len` bytes, or `None` when the backend should use its own memory.
    fn loan(&mut self, len: usize) -> Option<Loan>;
}

/// No loans: the backend uses its own memory (grabbing to files, tests).
pub struct NoLoans;

impl Loans for NoLoans {
    fn loan(&mut self, _len: usize) -> Option<Loan> {
        None
    }
}

impl Loans for agvloc_bus::FramePublisher<agvloc_bus::ipc::Service> {
    fn loan(&mut self, len: usize) -> Option<Loan> {
        match agvloc_bus::SlicePublisher::loan(self, len) {
            Ok(l) => Some(l),
            Err(e) => {
                tracing::debug!("camera: no loan of {len} bytes ({e}); the stream copies");
                None
            }
        }
    }
}

/// A camera: open, configure, start, frames, stop.
pub trait Camera {
    /// Who the device is.
    fn info(&self) -> DeviceInfo;
    /// Every feature worth showing (`camera info`): name and value as text.
    fn features(&mut self) -> Vec<(String, String)> {
        Vec::new()
    }
    /// Sets what `s` asks (validated first) and reads back what the device accepted.
    fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError>;
    /// Starts streaming; a zero-copy backend takes its buffers from `loans`.
    fn start(&mut self, loans: &mut dyn Loans) -> Result<(), CameraError>;
    /// The next frame, waiting up to `timeout`. `loans` replaces the buffer handed out.
    fn next(&mut self, timeout: Duration, loans: &mut dyn Loans) -> Result<Grab<'_>, CameraError>;
    /// Stops streaming (and gives back every loan).
    fn stop(&mut self);
    /// Sets the exposure while streaming; returns what the device set, µs.
    fn set_exposure_us(&mut self, us: f64) -> Result<f64, CameraError>;
    /// Sets the sensor window while streaming (restarting the stream where the device needs
    /// it); returns the window the device set.
    fn set_window(&mut self, roi: Roi, loans: &mut dyn Loans) -> Result<Roi, CameraError>;
    /// Frames the device or its transport dropped before they reached the host.
    fn dropped(&self) -> u64 {
        0
    }
}

/// How a `--device` string names a camera.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceSpec {
    /// A GenICam camera by Aravis id, serial number or IP address (`aravis:ID` or bare).
    Aravis(String),
    /// A V4L2 device node (`v4l2:/dev/video0` or a path under /dev/).
    V4l2(PathBuf),
    /// A folder of images (`seq:DIR` or a directory).
    Sequence(PathBuf),
    /// Recorded frames (`replay:FILE` or a `.mcap` file).
    Replay(PathBuf),
}

impl DeviceSpec {
    /// Parses a `--device` value.
    pub fn parse(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.is_empty() {
            return Err("--device is empty: give an id, an address, a /dev/video path, a folder or a .mcap file".into());
        }
        if let Some((kind, rest)) = s.split_once(':') {
            let rest = rest.trim();
            match kind {
                "aravis" | "gige" | "u3v" => return Ok(Self::Aravis(rest.to_owned())),
                "v4l2" => return Ok(Self::V4l2(rest.into())),
                "seq" | "sequence" => return Ok(Self::Sequence(rest.into())),
                "replay" => return Ok(Self::Replay(rest.into())),
                _ => {}
            }
        }
        let p = std::path::Path::new(s);
        if s.starts_with("/dev/") {
            Ok(Self::V4l2(p.into()))
        } else if p.extension().is_some_and(|e| e == "mcap") {
            Ok(Self::Replay(p.into()))
        } else if p.is_dir() || s.contains('/') {
            // A path (no camera id or address has a slash): a folder of images.
            Ok(Self::Sequence(p.into()))
        } else {
            Ok(Self::Aravis(s.to_owned()))
        }
    }
}

/// Options of the file backends (rate, loop), from the command line.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FileOptions {
    /// Frame rate of an image sequence without a sidecar file, Hz.
    pub rate_hz: Option<f64>,
    /// Start again at the end.
    pub looped: bool,
    /// Hand out frames as fast as they are asked for, not at their times.
    pub as_fast_as_possible: bool,
    /// A recording's frames: this topic's (`back/camera/frame` for a back camera); none:
    /// `camera/frame`.
    pub frames_topic: Option<&'static str>,
}

/// Opens the camera `spec` names.
pub fn open(
    spec: &DeviceSpec,
    files: &FileOptions,
    clock: std::sync::Arc<dyn agvloc_bus::clock::Clock>,
) -> Result<Box<dyn Camera>, CameraError> {
    match spec {
        DeviceSpec::Sequence(p) => Ok(Box::new(sequence::ImageSequence::open(p, files, clock)?)),
        DeviceSpec::Replay(p) => Ok(Box::new(replay::RecordedFrames::open(p, files, clock)?)),
        #[cfg(feature = "aravis")]
        DeviceSpec::Aravis(id) => Ok(Box::new(gige::AravisCamera::open(id, clock)?)),
        #[cfg(not(feature = "aravis"))]
        DeviceSpec::Aravis(id) => Err(CameraError::Unsupported(format!(
            "`{id}` names a GenICam camera, and this agvloc was built without Aravis \
             (build with --features aravis; docs/camera.md)"
        ))),
        #[cfg(feature = "v4l2")]
        DeviceSpec::V4l2(p) => Ok(Box::new(v4l2::V4l2Camera::open(p, clock)?)),
        #[cfg(not(feature = "v4l2"))]
        DeviceSpec::V4l2(p) => Err(CameraError::Unsupported(format!(
            "{} is a V4L2 device, and this agvloc was built without V4L2 \
             (build with --features v4l2; docs/camera.md)",
            p.display()
        ))),
    }
}

/// Every camera the built backends find (GenICam cameras, V4L2 device nodes).
pub fn list() -> Result<Vec<DeviceInfo>, CameraError> {
    #[allow(unused_mut)]
    let mut out = Vec::new();
    #[cfg(feature = "aravis")]
    out.extend(gige::list()?);
    #[cfg(feature = "v4l2")]
    out.extend(v4l2::list());
    Ok(out)
}

/// The backends this build has.
pub fn backends() -> Vec<&'static str> {
    #[allow(unused_mut)]
    let mut b = vec!["sequence", "replay"];
    #[cfg(feature = "aravis")]
    b.push("aravis");
    #[cfg(feature = "v4l2")]
    b.push("v4l2");
    b
}

/// The tests' scratch directories (shared with the workspace's integration tests).
#[cfg(test)]
#[path = "../../../tests/common/scratch.rs"]
mod scratch;

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn device_specs_name_their_backend() {
        assert_eq!(
            DeviceSpec::parse("127.0.0.1").unwrap(),
            DeviceSpec::Aravis("127.0.0.1".into())
        );
        assert_eq!(
            DeviceSpec::parse("aravis:Aravis-Fake-GV01").unwrap(),
            DeviceSpec::Aravis("Aravis-Fake-GV01".into())
        );
        assert_eq!(
            DeviceSpec::parse("/dev/video0").unwrap(),
            DeviceSpec::V4l2("/dev/video0".into())
        );
        assert_eq!(
            DeviceSpec::parse("run.mcap").unwrap(),
            DeviceSpec::Replay("run.mcap".into())
        );
        assert_eq!(
            DeviceSpec::parse("seq:/data/frames").unwrap(),
            DeviceSpec::Sequence("/data/frames".into())
        );
        assert!(DeviceSpec::parse(" ").is_err());
    }

    #[test]
    fn settings_refuse_nonsense_before_any_device_sees_it() {
        let ok = Settings {
            exposure_us: Some(2000.0),
            gain_db: Some(0.0),
            frame_rate_hz: Some(25.0),
            pixel_format: Some(PIXEL_FORMAT_MONO8),
            ..Settings::default()
        };
        assert!(ok.validate().is_ok());
        for bad in [
            Settings {
                exposure_us: Some(f64::NAN),
                ..Settings::default()
            },
            Settings {
                exposure_us: Some(-1.0),
                ..Settings::default()
            },
            Settings {
                frame_rate_hz: Some(f64::INFINITY),
                ..Settings::default()
            },
            Settings {
                gain_db: Some(1e9),
                ..Settings::default()
            },
            Settings {
                pixel_format: Some(0x0210_0014),
                ..Settings::default()
            },
            Settings {
                packet_size: Some(100_000),
                ..Settings::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn windows_parse_and_fit() {
        let r = Roi::parse("100,200,640,480").unwrap();
        assert_eq!((r.x, r.y, r.width, r.height), (100, 200, 640, 480));
        assert!(r.within(2560, 2048));
        assert!(!Roi::parse("2000,0,640,480").unwrap().within(2560, 2048));
        assert!(Roi::parse("1,2,3").is_err());
        assert!(Roi::parse("1,2,0,4").is_err());
        assert!(Roi::parse("-1,2,3,4").is_err());
    }
}

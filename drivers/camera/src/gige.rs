//! GenICam cameras (GigE Vision, USB3 Vision) through libaravis 0.8 (feature `aravis`).
//!
//! **Zero copy.** When the stream is started with loans ([`Loans`]), every stream buffer wraps
//! a loaned `camera/frame` sample (`arv_buffer_new_full` over shared memory): GVSP packets and
//! USB3 transfers land directly in the message. A completed buffer's sample is handed out as
//! [`Pixels::Loaned`] and sent as it is; a fresh sample is loaned and wrapped in its place.
//! Without loans the stream uses Aravis's own buffers and the pixels are borrowed (one copy into
//! the bus later). Frames whose size differs from the loan (a device that changed its window on
//! its own) are copied.
//!
//! **Times.** A frame's device timestamp (`arv_buffer_get_timestamp`, ns) and the host's wall
//! clock at the arrival of its first packet (`arv_buffer_get_system_timestamp`), carried onto the
//! monotonic clock, go to the node's clock mapper.
// Aravis's buffers over shared memory and the pixel slices of its own buffers need raw pointers.
#![allow(unsafe_code)]

use crate::{
    Applied, Camera, CameraError, DeviceInfo, FrameMeta, Grab, Loan, Loans, Pixels, Roi, Settings,
    Trigger,
};
use agvloc_bus::clock::Clock;
use aravis::glib::object::Cast;
use aravis::prelude::*;
use aravis::{Buffer, BufferStatus, PixelFormat};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Aravis's device list is global state: one caller at a time.
static ARAVIS: Mutex<()> = Mutex::new(());

/// Stream buffers queued at once.
pub const STREAM_BUFFERS: usize = 4;

fn lossy(s: &std::ffi::CStr) -> String {
    s.to_string_lossy().into_owned()
}

/// The GenICam cameras Aravis finds (GigE Vision discovery on every interface, USB3 Vision).
pub fn list() -> Result<Vec<DeviceInfo>, CameraError> {
    let _g = ARAVIS.lock().unwrap_or_else(|e| e.into_inner());
    // SAFETY: Aravis's global device list is only touched under the lock above.
    let devices = unsafe { aravis::get_device_list() };
    Ok(devices
        .into_iter()
        .map(|d| DeviceInfo {
            id: lossy(&d.id),
            backend: "aravis".into(),
            vendor: lossy(&d.vendor),
            model: lossy(&d.model),
            serial: String::new(),
            firmware: String::new(),
            address: lossy(&d.address),
            protocol: lossy(&d.protocol),
        })
        .collect())
}

/// A GenICam camera.
pub struct AravisCamera {
    id: String,
    camera: aravis::Camera,
    stream: Option<aravis::Stream>,
    clock: Arc<dyn Clock>,
    /// Loans wrapped by the stream's buffers, by their address.
    loans: HashMap<usize, Loan>,
    /// Aravis's own buffer handed out last (pushed back at the next call).
    held: Option<Buffer>,
    payload: usize,
    exposure_us: f64,
    gain_db: f64,
    /// Frames still exposed with `previous_us` after a change (a camera applies a new
    /// exposure at the next frame start or the one after).
    settle_frames: u32,
    previous_us: f64,
    copy: Vec<u8>,
    settings: Settings,
}

fn gerr<'a>(id: &'a str, what: &str) -> impl Fn(aravis::glib::Error) -> CameraError + 'a {
    let what = what.to_owned();
    move |e| CameraError::Feature {
        device: id.to_owned(),
        feature: what.clone(),
        reason: e.to_string(),
    }
}

impl AravisCamera {
    /// Opens the camera `id`: an Aravis device id, an IP address, or a serial number of a
    /// camera that [`list`] finds.
    pub fn open(id: &str, clock: Arc<dyn Clock>) -> Result<Self, CameraError> {
        let _g = ARAVIS.lock().unwrap_or_else(|e| e.into_inner());
        let camera = match aravis::Camera::new(Some(id)) {
            Ok(c) => c,
            Err(first) => {
                // A serial number: find the device that has it.
                // SAFETY: under the lock.
                let by_serial = unsafe { aravis::get_device_list() }
                    .into_iter()
                    .find(|d| lossy(&d.id).ends_with(id) || lossy(&d.physical_id) == id);
                match by_serial {
                    Some(d) => aravis::Camera::new(Some(&lossy(&d.id))).map_err(|e| {
                        CameraError::Device {
                            device: id.to_owned(),
                            reason: e.to_string(),
                        }
                    })?,
                    None => {
                        let reason = format!("cannot open it: {first} (see agvloc camera list)");
                        return Err(CameraError::Device {
                            device: id.to_owned(),
                            reason,
                        });
                    }
                }
            }
        };
        let exposure_us = camera.exposure_time().unwrap_or(0.0);
        Ok(Self {
            id: id.to_owned(),
            gain_db: camera.gain().unwrap_or(0.0),
            camera,
            stream: None,
            clock,
            loans: HashMap::new(),
            held: None,
            payload: 0,
            exposure_us,
            settle_frames: 0,
            previous_us: exposure_us,
            copy: Vec::new(),
            settings: Settings::default(),
        })
    }

    fn feature_string(&self, name: &str) -> Option<String> {
        if !self.camera.is_feature_available(name).unwrap_or(false) {
            return None;
        }
        self.camera
            .string(name)
            .map(|s| s.to_string())
            .or_else(|_| self.camera.integer(name).map(|v| v.to_string()))
            .or_else(|_| self.camera.float(name).map(|v| format!("{v}")))
            .ok()
    }

    fn read_back(&self, want: &Settings) -> Applied {
        let c = &self.camera;
        let (x, y, w, h) = c.region().unwrap_or((0, 0, 0, 0));
        let pf = c.pixel_format().map(PixelFormat::raw).unwrap_or(0);
        let sensor = |name: &str, fallback: i32| {
            c.integer(name)
                .ok()
                .and_then(|v| u32::try_from(v).ok())
                .unwrap_or(u32::try_from(fallback.max(0)).unwrap_or(0))
        };
        let mut a = Applied {
            pixel_format: pf,
            pixel_format_name: crate::pixel_format_name(pf)
                .map(str::to_owned)
                .unwrap_or_else(|| format!("0x{pf:08x}")),
            roi: Roi {
                x: u32::try_from(x).unwrap_or(0),
                y: u32::try_from(y).unwrap_or(0),
                width: u32::try_from(w).unwrap_or(0),
                height: u32::try_from(h).unwrap_or(0),
            },
            sensor_width: sensor("SensorWidth", x.saturating_add(w)),
            sensor_height: sensor("SensorHeight", y.saturating_add(h)),
            exposure_us: c.exposure_time().unwrap_or(0.0),
            gain_db: c.gain().unwrap_or(0.0),
            frame_rate_hz: c.frame_rate().unwrap_or(0.0),
            trigger: want.trigger.unwrap_or_default(),
            packet_size: if c.is_gv_device() {
                c.gv_get_packet_size().unwrap_or(0)
            } else {
                0
            },
            payload_bytes: c.payload().unwrap_or(0) as usize,
            warnings: Vec::new(),
        };
        if let Some(p) = want.pixel_format {
            if p != pf {
                a.warnings.push(format!(
                    "pixel format: asked {}, the device set {}",
                    crate::pixel_format_name(p).unwrap_or("?"),
                    a.pixel_format_name
                ));
            }
        }
        if let Some(r) = want.roi {
            if r != a.roi {
                a.warnings.push(format!(
                    "sensor window: asked {r:?}, the device set {:?}",
                    a.roi
                ));
            }
        }
        a.check("exposure (µs)", want.exposure_us, a.exposure_us, 0.02);
        a.check("gain (dB)", want.gain_db, a.gain_db, 0.02);
        a.check("frame rate (Hz)", want.frame_rate_hz, a.frame_rate_hz, 0.02);
        if let Some(p) = want.packet_size {
            a.check(
                "packet size (bytes)",
                Some(f64::from(p)),
                f64::from(a.packet_size),
                0.0,
            );
        }
        if crate::pixel_format_name(pf).is_none() {
            a.warnings.push(format!(
                "pixel format {}: agvloc reads Mono8/10/12/16 only; set one with --pixel-format",
                a.pixel_format_name
            ));
        }
        a
    }

    /// A stream buffer: a wrapped loan if one is given, else Aravis's own memory.
    fn buffer(&mut self, loans: &mut dyn Loans) -> Buffer {
        self.loaned_buffer(loans)
            .unwrap_or_else(|| Buffer::new_allocate(self.payload))
    }

    /// A stream buffer over a fresh loan, kept in `self.loans`; `None` when no loan is given.
    fn loaned_buffer(&mut self, loans: &mut dyn Loans) -> Option<Buffer> {
        let mut loan = loans.loan(self.payload)?;
        let len = loan.len();
        let ptr = loan.as_mut_ptr();
        self.loans.insert(ptr as usize, loan);
        // SAFETY: the loan's memory stays valid and unmoved while it is in `self.loans`, and
        // the buffer is dropped (the stream stopped) before the loan is.
        Some(unsafe { Buffer::new_preallocated_borrowed(ptr, len) })
    }

    fn start_stream(&mut self, loans: &mut dyn Loans) -> Result<(), CameraError> {
        let id = self.id.clone();
        self.payload = self.camera.payload().map_err(gerr(&id, "PayloadSize"))? as usize;
        if self.payload == 0 {
            return Err(CameraError::Device {
                device: id,
                reason: "the device reports a payload of 0 bytes".into(),
            });
        }
        let stream = self.camera.create_stream().map_err(gerr(&id, "stream"))?;
        if let Some(gv) = stream.downcast_ref::<aravis::GvStream>() {
            if let Some(b) = self.settings.socket_buffer_bytes {
                gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Fixed);
                gv.set_socket_buffer_size(i32::try_from(b).unwrap_or(i32::MAX));
            } else {
                gv.set_socket_buffer(aravis::GvStreamSocketBuffer::Auto);
            }
        }
        for _ in 0..STREAM_BUFFERS {
            let b = self.buffer(loans);
            stream.push_buffer(b);
        }
        self.stream = Some(stream);
        self.camera
            .start_acquisition()
            .map_err(gerr(&id, "AcquisitionStart"))?;
        Ok(())
    }

    fn stop_stream(&mut self) {
        self.settle_frames = 0;
        let _ = self.camera.stop_acquisition();
        self.held = None;
        if let Some(s) = self.stream.take() {
            // The stream (its thread and every queued buffer) goes before the loans it wraps.
            drop(s);
        }
        self.loans.clear();
    }
}

impl Drop for AravisCamera {
    fn drop(&mut self) {
        self.stop_stream();
    }
}

/// Converts a host wall-clock time (ns since the epoch) to the host monotonic clock.
fn wall_to_mono(wall_ns: u64, mono_now_ns: u64) -> u64 {
    let now_wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let age = now_wall.saturating_sub(wall_ns);
    mono_now_ns.saturating_sub(age)
}

impl Camera for AravisCamera {
    fn info(&self) -> DeviceInfo {
        let c = &self.camera;
        let s = |r: Result<aravis::glib::GString, aravis::glib::Error>| {
            r.map(|v| v.to_string()).unwrap_or_default()
        };
        DeviceInfo {
            id: s(c.device_id()),
            backend: "aravis".into(),
            vendor: s(c.vendor_name()),
            model: s(c.model_name()),
            serial: s(c.device_serial_number()),
            firmware: self
                .feature_string("DeviceFirmwareVersion")
                .or_else(|| self.feature_string("DeviceVersion"))
                .unwrap_or_default(),
            address: self.id.clone(),
            protocol: if c.is_gv_device() {
                "GigEVision".into()
            } else if c.is_uv_device() {
                "USB3Vision".into()
            } else {
                "GenICam".into()
            },
        }
    }

    fn features(&mut self) -> Vec<(String, String)> {
        [
            "DeviceVendorName",
            "DeviceModelName",
            "DeviceSerialNumber",
            "DeviceVersion",
            "DeviceFirmwareVersion",
            "SensorWidth",
            "SensorHeight",
            "Width",
            "Height",
            "OffsetX",
            "OffsetY",
            "PixelFormat",
            "ExposureTime",
            "ExposureTimeAbs",
            "Gain",
            "GainRaw",
            "AcquisitionFrameRate",
            "TriggerMode",
            "TriggerSource",
            "PayloadSize",
            "GevSCPSPacketSize",
            "GevLinkSpeed",
            "DeviceLinkSpeed",
            "GevTimestampTickFrequency",
        ]
        .iter()
        .filter_map(|n| self.feature_string(n).map(|v| ((*n).to_owned(), v)))
        .collect()
    }

    fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError> {
        let id = self.id.clone();
        s.validate().map_err(|reason| CameraError::Feature {
            device: id.clone(),
            feature: "settings".into(),
            reason,
        })?;
        let c = &self.camera;
        if let Some(p) = s.pixel_format {
            c.set_pixel_format(PixelFormat::from_raw(p))
                .map_err(gerr(&id, "PixelFormat"))?;
        }
        if let Some(r) = s.roi {
            let i = |v: u32| i32::try_from(v).unwrap_or(i32::MAX);
            c.set_region(i(r.x), i(r.y), i(r.width), i(r.height))
                .map_err(gerr(&id, "Width/Height/OffsetX/OffsetY"))?;
        }
        if let Some(e) = s.exposure_us {
            c.set_exposure_time(e).map_err(gerr(&id, "ExposureTime"))?;
        }
        if let Some(g) = s.gain_db {
            c.set_gain(g).map_err(gerr(&id, "Gain"))?;
        }
        match s.trigger {
            Some(Trigger::Line1) => c.set_trigger("Line1").map_err(gerr(&id, "TriggerSource"))?,
            Some(Trigger::Software) => c
                .set_trigger("Software")
                .map_err(gerr(&id, "TriggerSource"))?,
            Some(Trigger::FreeRun) => c.clear_triggers().map_err(gerr(&id, "TriggerMode"))?,
            None => {}
        }
        if let Some(f) = s.frame_rate_hz {
            c.set_frame_rate(f)
                .map_err(gerr(&id, "AcquisitionFrameRate"))?;
        }
        if c.is_gv_device() {
            match s.packet_size {
                Some(p) => c
                    .gv_set_packet_size(i32::try_from(p).unwrap_or(i32::MAX))
                    .map_err(gerr(&id, "GevSCPSPacketSize"))?,
                None => {
                    if let Err(e) = c.gv_auto_packet_size() {
                        tracing::debug!("camera {id}: packet size negotiation: {e}");
                    }
                }
            }
        }
        self.settings = s.clone();
        let a = self.read_back(s);
        self.exposure_us = a.exposure_us;
        self.previous_us = a.exposure_us;
        self.gain_db = a.gain_db;
        Ok(a)
    }

    fn start(&mut self, loans: &mut dyn Loans) -> Result<(), CameraError> {
        self.start_stream(loans)
    }

    fn next(&mut self, timeout: Duration, loans: &mut dyn Loans) -> Result<Grab<'_>, CameraError> {
        let Some(stream) = self.stream.clone() else {
            return Err(CameraError::Device {
                device: self.id.clone(),
                reason: "not streaming".into(),
            });
        };
        if let Some(b) = self.held.take() {
            // Aravis's own buffer back in the queue, unless a loan can take its place again
            // (a loan refused once does not cost the zero copy for good).
            stream.push_buffer(self.loaned_buffer(loans).unwrap_or(b));
        }
        let Some(buffer) = stream.timeout_pop_buffer(timeout.as_micros() as u64) else {
            return Ok(Grab::Timeout);
        };
        let frame_id = buffer.frame_id();
        let status = buffer.status();
        if status != BufferStatus::Success {
            stream.push_buffer(buffer);
            return Ok(Grab::Incomplete {
                frame_id,
                reason: format!("{status:?}"),
            });
        }
        let mono_now = self.clock.now_ns();
        let host_rx_ns = match buffer.system_timestamp() {
            0 => mono_now,
            wall => wall_to_mono(wall, mono_now),
        };
        let roi = Roi {
            x: u32::try_from(buffer.image_x()).unwrap_or(0),
            y: u32::try_from(buffer.image_y()).unwrap_or(0),
            width: u32::try_from(buffer.image_width()).unwrap_or(0),
            height: u32::try_from(buffer.image_height()).unwrap_or(0),
        };
        let pixel_format = buffer.image_pixel_format().raw();
        // A new exposure takes effect from the third frame after it was set (GenICam cameras
        // apply it at the next frame start, or the one after).
        let exposure_us = if self.settle_frames > 0 {
            self.settle_frames -= 1;
            self.previous_us
        } else {
            self.exposure_us
        };
        let meta = FrameMeta {
            device_ns: Some(buffer.timestamp()).filter(|t| *t != 0),
            host_rx_ns,
            frame_id,
            roi,
            pixel_format,
            exposure_us,
            gain_db: self.gain_db,
            mid_exposure: false,
        };
        let n = crate::bytes_per_pixel(pixel_format)
            .map(|b| b * roi.width as usize * roi.height as usize)
            .unwrap_or(0);
        let (ptr, len) = buffer.data();
        if let Some(loan) = self.loans.remove(&(ptr as usize)) {
            // The buffer's memory is the loan: drop the buffer (it owns nothing), queue a fresh
            // loan in its place, and hand the written loan out.
            drop(buffer);
            let fresh = self.buffer(loans);
            stream.push_buffer(fresh);
            if n == loan.len() {
                // SAFETY: Aravis reported the frame complete and the image fills the loan, so
                // every byte of it was written; the buffer that held the pointer is gone.
                let written = unsafe { loan.assume_written() };
                return Ok(Grab::Frame(meta, Pixels::Loaned(written)));
            }
            if n > loan.len() || n > len {
                return Ok(Grab::Incomplete {
                    frame_id,
                    reason: format!("frame of {n} bytes in a buffer of {}", loan.len()),
                });
            }
            // The image is shorter than the payload (chunk data, padding): only its bytes were
            // written; copy them and give the loan back unsent.
            self.copy.clear();
            // SAFETY: the first `n` bytes of the loan are the complete image Aravis wrote.
            self.copy
                .extend_from_slice(unsafe { std::slice::from_raw_parts(ptr as *const u8, n) });
            drop(loan);
            return Ok(Grab::Frame(meta, Pixels::Borrowed(&self.copy)));
        }
        if ptr.is_null() || n > len {
            stream.push_buffer(buffer);
            return Ok(Grab::Incomplete {
                frame_id,
                reason: format!("frame of {n} bytes in a buffer of {len}"),
            });
        }
        self.held = Some(buffer);
        // SAFETY: `ptr` is the held buffer's memory of `len` ≥ `n` bytes, valid until the buffer
        // is pushed back at the next call, which needs `&mut self` (the borrow ends first).
        let pixels = unsafe { std::slice::from_raw_parts(ptr as *const u8, n) };
        Ok(Grab::Frame(meta, Pixels::Borrowed(pixels)))
    }

    fn stop(&mut self) {
        self.stop_stream();
    }

    fn set_exposure_us(&mut self, us: f64) -> Result<f64, CameraError> {
        let id = self.id.clone();
        self.camera
            .set_exposure_time(us)
            .map_err(gerr(&id, "ExposureTime"))?;
        let set = self.camera.exposure_time().unwrap_or(us);
        self.previous_us = self.exposure_us;
        self.exposure_us = set;
        self.settle_frames = 2;
        Ok(set)
    }

    fn set_window(&mut self, roi: Roi, loans: &mut dyn Loans) -> Result<Roi, CameraError> {
        let id = self.id.clone();
        let i = |v: u32| i32::try_from(v).unwrap_or(i32::MAX);
        let (_, _, w, h) = self.camera.region().map_err(gerr(&id, "region"))?;
        let same_size = (w, h) == (i(roi.width), i(roi.height));
        // Offsets move on the fly where the device allows it; a new size needs new buffers.
        let on_the_fly = same_size
            && self.camera.set_integer("OffsetX", i64::from(roi.x)).is_ok()
            && self.camera.set_integer("OffsetY", i64::from(roi.y)).is_ok();
        if !on_the_fly {
            let (ox, oy, ow, oh) = self.camera.region().map_err(gerr(&id, "region"))?;
            self.stop_stream();
            if let Err(e) = self
                .camera
                .set_region(i(roi.x), i(roi.y), i(roi.width), i(roi.height))
            {
                // Back to the window it had, streaming again; the refusal is the caller's.
                let _ = self.camera.set_region(ox, oy, ow, oh);
                self.start_stream(loans)?;
                return Err(gerr(&id, "Width/Height/OffsetX/OffsetY")(e));
            }
            self.start_stream(loans)?;
        }
        let (x, y, w, h) = self.camera.region().map_err(gerr(&id, "region"))?;
        Ok(Roi {
            x: u32::try_from(x).unwrap_or(0),
            y: u32::try_from(y).unwrap_or(0),
            width: u32::try_from(w).unwrap_or(0),
            height: u32::try_from(h).unwrap_or(0),
        })
    }
}

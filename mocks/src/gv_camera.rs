//! A mock GigE Vision camera (feature `aravis`): libaravis's own fake GigE Vision device
//! (`ArvGvFakeCamera`, real GVCP control and GVSP streaming on a local address) whose frames are
//! the LED target as [`crate::render`] draws it, instead of Aravis's test ramp.
//!
//! - **Views**: one fixed view, or a sequence of views each shown for a number of frames, or any
//!   function of time ([`ViewSource`]).
//! - **GenICam features** of the fake device drive the image: `Width`/`Height`/`OffsetX`/
//!   `OffsetY` (the sensor window: the frame is the window's part of the full rendered view),
//!   `ExposureTimeAbs` and `GainRaw` (the rendered signal above the dark level is scaled by
//!   exposure ÷ reference exposure × 10^(gain/20), then clipped at 255: the renderer's peaks of
//!   230 DN are at the reference exposure), `AcquisitionFrameRate`, `PixelFormat` (Mono8, or
//!   Mono16 = Mono8 × 257, so that 255 is 65535).
//! - **Packet loss**: the fake device's `gvsp-lost-ratio`.
//! - Sensor noise: each view is rendered with sensor noise on every pixel for a few noise seeds
//!   at the reference exposure, and the frames cycle through them.
#![allow(unsafe_code)]

use crate::render::{render_targets, RenderConfig};
use agvloc_fusion::camera::Camera;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::Target;
use aravis::glib::translate::ToGlibPtr;
use std::ffi::c_void;
use std::sync::Mutex;

/// Register addresses of Aravis's fake camera (`arvfakecamera.h`).
mod reg {
    pub const SENSOR_WIDTH: u32 = 0x11c;
    pub const SENSOR_HEIGHT: u32 = 0x118;
    pub const WIDTH: u32 = 0x100;
    pub const HEIGHT: u32 = 0x104;
    pub const EXPOSURE_TIME_US: u32 = 0x120;
    pub const FRAME_PERIOD_US: u32 = 0x138;
}

/// When a frame is exposed, as the fill callback knows it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTime {
    /// Seconds since the mock started.
    pub elapsed_s: f64,
    /// The frame's device timestamp, ns: the fake device stamps the start of the exposure on
    /// the wall clock (`CLOCK_REALTIME`).
    pub device_ns: u64,
    /// The exposure time, µs.
    pub exposure_us: u32,
}

/// Where the camera is for a frame, or `None` when nothing is in view (the target blocked: a
/// dark frame).
pub type ViewSource = Box<dyn Fn(&FrameTime) -> Option<Pose> + Send + Sync>;

/// What the mock camera shows and how.
pub struct MockCameraConfig {
    /// The address to serve on (127.0.0.1 inside a private network namespace).
    pub address: String,
    /// Serial number (the device id becomes `Aravis-Fake-<serial>`).
    pub serial: String,
    /// The camera (resolution, intrinsics, lens).
    pub camera: Camera,
    /// The target.
    pub target: Target,
    /// More targets drawn in the same frames (a hall of several; with `source` only: the
    /// fixed views draw `target` alone). The camera is taken to be in front of every board
    /// (an LED seen from behind its board would be drawn too).
    pub more_targets: Vec<Target>,
    /// The views: fixed poses shown `frames_per_view` frames each, cycled.
    pub views: Vec<Pose>,
    /// Frames each view is shown for.
    pub frames_per_view: u64,
    /// Or a pose per time (overrides `views`).
    pub source: Option<ViewSource>,
    /// The renderer's settings (seed, dust, reflections…).
    pub render: RenderConfig,
    /// The exposure at which the rendered peaks are what the renderer draws, µs.
    pub reference_exposure_us: f64,
    /// Noise realisations per view.
    pub noise_frames: usize,
    /// Frame rate at start, Hz.
    pub frame_rate_hz: f64,
    /// Fraction of GVSP packets lost.
    pub lost_packet_ratio: f64,
    /// The distance at which the LEDs peak at the renderer's level at the reference exposure,
    /// m; nearer they are brighter by the square of the distance (`None`: as rendered at every
    /// distance).
    pub bright_at_m: Option<f64>,
}

/// A rendered view (full sensor), and its truth.
struct Rendered {
    pose: Pose,
    frames: Vec<Vec<u8>>,
    /// The LEDs' brightness against the rendered one (the distance's inverse square).
    brightness: f64,
}

/// What the fill callback reads, under a lock (it runs in the fake device's thread).
struct Fill {
    width: usize,
    height: usize,
    views: Vec<Rendered>,
    frames_per_view: u64,
    source: Option<(ViewSource, std::time::Instant)>,
    camera: Camera,
    target: Target,
    more_targets: Vec<Target>,
    render: RenderConfig,
    reference_exposure_us: f64,
    bright_at_m: Option<f64>,
    dark_dn: f64,
    frame: u64,
    /// The truth of every frame filled: (device timestamp ns, camera pose).
    truth: Vec<(u64, Pose)>,
    /// How long each recent fill took, µs: the device stamps a frame before it is drawn and
    /// sends it after, so this is the mock's readout latency.
    fill_us: std::collections::VecDeque<u32>,
}

/// The running mock camera. Dropping it stops the device.
pub struct MockGvCamera {
    gv: aravis::GvFakeCamera,
    fill: Box<Mutex<Fill>>,
}

/// Why the mock camera could not start.
#[derive(Debug, thiserror::Error)]
pub enum MockCameraError {
    /// The settings make no sense.
    #[error("mock camera: {0}")]
    Config(String),
    /// The fake device did not start (the address, or GVCP's port 3956 taken).
    #[error("mock camera: the GigE Vision device did not start on {0} (is the address on this machine, and UDP port 3956 free? another camera may be running)")]
    NotRunning(String),
}

fn render_view(
    camera: &Camera,
    targets: &[&Target],
    pose: &Pose,
    config: &RenderConfig,
    seed: u64,
) -> Vec<u8> {
    let c = RenderConfig {
        seed,
        ..config.clone()
    };
    render_targets(camera, targets, pose, &c).pixels
}

/// The fake device's fill callback: the window's part of the current view, scaled by exposure
/// and gain.
unsafe extern "C" fn fill_pattern(
    buffer: *mut aravis_sys::ArvBuffer,
    data: *mut c_void,
    exposure_time_us: u32,
    gain: u32,
    pixel_format: aravis_sys::ArvPixelFormat,
) {
    if buffer.is_null() || data.is_null() {
        return;
    }
    // SAFETY: `data` is the `Mutex<Fill>` boxed in `MockGvCamera`, which outlives the device.
    let fill = unsafe { &*(data as *const Mutex<Fill>) };
    let Ok(mut f) = fill.lock() else {
        return;
    };
    let began = std::time::Instant::now();
    let (mut x, mut y, mut w, mut h) = (0, 0, 0, 0);
    // SAFETY: a valid buffer handed by the fake device; the out-pointers are locals.
    unsafe { aravis_sys::arv_buffer_get_image_region(buffer, &mut x, &mut y, &mut w, &mut h) };
    let (x, y, w, h) = (
        x.max(0) as usize,
        y.max(0) as usize,
        w.max(0) as usize,
        h.max(0) as usize,
    );
    if x + w > f.width || y + h > f.height {
        return;
    }
    // Only Mono8 and Mono16 are drawn: the fake device sized the buffer for the window at
    // the format's own bits per pixel, so any other format is left as it is (never written
    // past its end).
    let bpp = match pixel_format {
        aravis_sys::ARV_PIXEL_FORMAT_MONO_8 => 1,
        aravis_sys::ARV_PIXEL_FORMAT_MONO_16 => 2,
        _ => return,
    };
    // SAFETY: the data pointer of the device's image buffer, allocated for the payload of the
    // window at stream start (the fake device refuses to call us with a larger window).
    let out_ptr = unsafe { aravis_sys::arv_buffer_get_data(buffer, std::ptr::null_mut()) };
    if out_ptr.is_null() {
        return;
    }
    // SAFETY: see above: `w × h × bpp` bytes fit the buffer.
    let out = unsafe { std::slice::from_raw_parts_mut(out_ptr, w * h * bpp) };
    // SAFETY: valid buffer (its timestamp was set just before this call).
    let ts = unsafe { aravis_sys::arv_buffer_get_timestamp(buffer) };
    let k = f.frame;
    f.frame += 1;
    let (pose, src): (Option<Pose>, Vec<u8>);
    // The source frame's width and where the window starts in it.
    let mut stride = (f.width, x, y);
    let (frame, brightness): (&[u8], f64) = if let Some((source, t0)) = &f.source {
        let when = FrameTime {
            elapsed_s: t0.elapsed().as_secs_f64(),
            device_ns: ts,
            exposure_us: exposure_time_us,
        };
        pose = source(&when);
        // Only the window is rendered: the same camera with its principal point moved by the
        // window's offset draws exactly the window's pixels.
        let window = Camera {
            width: w as u32,
            height: h as u32,
            cx: f.camera.cx - x as f64,
            cy: f.camera.cy - y as f64,
            ..f.camera
        };
        stride = (w, 0, 0);
        match &pose {
            Some(p) => {
                let targets: Vec<&Target> =
                    std::iter::once(&f.target).chain(&f.more_targets).collect();
                src = render_view(
                    &window,
                    &targets,
                    p,
                    &f.render,
                    f.render.seed.wrapping_add(k),
                );
                (&src, brightness(&f.target, p, f.bright_at_m))
            }
            None => {
                src = vec![f.dark_dn.round().clamp(0.0, 255.0) as u8; w * h];
                (&src, 1.0)
            }
        }
    } else {
        let view = ((k / f.frames_per_view.max(1)) as usize) % f.views.len().max(1);
        let Some(v) = f.views.get(view) else {
            return;
        };
        pose = Some(v.pose);
        let n = v.frames.len().max(1);
        (&v.frames[(k as usize) % n], v.brightness)
    };
    let scale = f64::from(exposure_time_us) / f.reference_exposure_us
        * 10f64.powf(f64::from(gain) / 20.0)
        * brightness;
    let dark = f.dark_dn;
    let lut: Vec<u16> = (0..256)
        .map(|v| {
            let s = (dark + (f64::from(v) - dark).max(0.0) * scale).clamp(0.0, 255.0);
            s.round() as u16
        })
        .collect();
    for row in 0..h {
        let (sw, sx, sy) = stride;
        let Some(src_row) = frame.get((sy + row) * sw + sx..(sy + row) * sw + sx + w) else {
            return;
        };
        let dst = &mut out[row * w * bpp..(row + 1) * w * bpp];
        if bpp == 1 {
            for (d, s) in dst.iter_mut().zip(src_row) {
                *d = lut[usize::from(*s)] as u8;
            }
        } else {
            for (d, s) in dst.chunks_exact_mut(2).zip(src_row) {
                d.copy_from_slice(&(lut[usize::from(*s)] * 257).to_le_bytes());
            }
        }
    }
    if let Some(pose) = pose {
        f.truth.push((ts, pose));
    }
    let took = began.elapsed().as_micros().min(u128::from(u32::MAX)) as u32;
    f.fill_us.push_back(took);
    if f.fill_us.len() > 1000 {
        f.fill_us.pop_front();
    }
    if f.truth.len() > 10_000 {
        f.truth.drain(..5_000);
    }
}

/// The LEDs' brightness seen from `pose` against the rendered one: (bright_at ÷ distance)².
fn brightness(target: &Target, pose: &Pose, bright_at_m: Option<f64>) -> f64 {
    match bright_at_m {
        Some(b) => {
            let d = (pose.camera_centre() - target.centre_m).norm().max(0.1);
            (b / d).powi(2)
        }
        None => 1.0,
    }
}

impl MockGvCamera {
    /// Renders the views and starts the device.
    pub fn start(config: MockCameraConfig) -> Result<Self, MockCameraError> {
        let c = &config;
        if c.views.is_empty() && c.source.is_none() {
            return Err(MockCameraError::Config("no view to show".into()));
        }
        if !(c.reference_exposure_us.is_finite() && c.reference_exposure_us > 0.0) {
            return Err(MockCameraError::Config(format!(
                "reference exposure {} µs must be above 0",
                c.reference_exposure_us
            )));
        }
        if !(c.frame_rate_hz.is_finite() && c.frame_rate_hz > 0.0 && c.frame_rate_hz <= 1000.0) {
            return Err(MockCameraError::Config(format!(
                "frame rate {} Hz must be above 0 and at most 1000",
                c.frame_rate_hz
            )));
        }
        if c.bright_at_m.is_some_and(|b| !(b.is_finite() && b > 0.0)) {
            return Err(MockCameraError::Config(
                "brightness distance must be above 0 m".into(),
            ));
        }
        if !(0.0..1.0).contains(&c.lost_packet_ratio) {
            return Err(MockCameraError::Config(format!(
                "lost packet ratio {} must be in [0, 1)",
                c.lost_packet_ratio
            )));
        }
        let noise = c.noise_frames.clamp(1, 16);
        let views = c
            .views
            .iter()
            .enumerate()
            .map(|(i, pose)| Rendered {
                pose: *pose,
                brightness: brightness(&c.target, pose, c.bright_at_m),
                frames: (0..noise)
                    .map(|s| {
                        render_view(
                            &c.camera,
                            &[&c.target],
                            pose,
                            &c.render,
                            c.render
                                .seed
                                .wrapping_mul(1000)
                                .wrapping_add((i * 16 + s) as u64),
                        )
                    })
                    .collect(),
            })
            .collect();
        let config_source = config.source;
        let fill = Box::new(Mutex::new(Fill {
            width: config.camera.width as usize,
            height: config.camera.height as usize,
            views,
            frames_per_view: config.frames_per_view,
            source: config_source.map(|s| (s, std::time::Instant::now())),
            camera: config.camera,
            target: config.target.clone(),
            more_targets: config.more_targets.clone(),
            render: config.render.clone(),
            reference_exposure_us: config.reference_exposure_us,
            bright_at_m: config.bright_at_m,
            dark_dn: config.render.dark_dn,
            frame: 0,
            truth: Vec::new(),
            fill_us: std::collections::VecDeque::new(),
        }));
        let gv = aravis::GvFakeCamera::new(Some(&config.address), Some(&config.serial));
        if !gv.is_running() {
            return Err(MockCameraError::NotRunning(config.address.clone()));
        }
        gv.set_gvsp_lost_ratio(config.lost_packet_ratio);
        let Some(fake) = gv.fake_camera() else {
            return Err(MockCameraError::NotRunning(config.address.clone()));
        };
        let (w, h) = (config.camera.width, config.camera.height);
        for (r, v) in [
            (reg::SENSOR_WIDTH, w),
            (reg::SENSOR_HEIGHT, h),
            (reg::WIDTH, w),
            (reg::HEIGHT, h),
            (
                reg::EXPOSURE_TIME_US,
                config.reference_exposure_us.round() as u32,
            ),
            (
                reg::FRAME_PERIOD_US,
                (1e6 / config.frame_rate_hz).round() as u32,
            ),
        ] {
            fake.write_register(r, v);
        }
        let data = &*fill as *const Mutex<Fill> as *mut c_void;
        // SAFETY: the callback reads `data` (the boxed mutex) only while the device runs; the
        // box lives in `Self` and the device is stopped (dropped) before it.
        unsafe {
            aravis_sys::arv_fake_camera_set_fill_pattern(
                fake.to_glib_none().0,
                Some(fill_pattern),
                data,
            );
        }
        Ok(Self { gv, fill })
    }

    /// Frames filled so far.
    pub fn frames(&self) -> u64 {
        self.fill.lock().map_or(0, |f| f.frame)
    }

    /// How long the recent fills took, µs: the fastest and the median (`None` before the first).
    pub fn fill_us(&self) -> Option<(u32, u32)> {
        let f = self.fill.lock().ok()?;
        let mut v: Vec<u32> = f.fill_us.iter().copied().collect();
        v.sort_unstable();
        Some((*v.first()?, v[v.len() / 2]))
    }

    /// The pose of the camera in the frame with device timestamp `ts` (ns), if it was filled.
    pub fn truth(&self, ts: u64) -> Option<Pose> {
        let f = self.fill.lock().ok()?;
        f.truth.iter().find(|(t, _)| *t == ts).map(|(_, p)| *p)
    }
}

impl Drop for MockGvCamera {
    fn drop(&mut self) {
        // Restore the default pattern before the fill state goes: the device thread stops with
        // the last reference to `gv`, which is dropped right after this.
        if let Some(fake) = self.gv.fake_camera() {
            // SAFETY: a NULL callback restores Aravis's own pattern.
            unsafe {
                aravis_sys::arv_fake_camera_set_fill_pattern(
                    fake.to_glib_none().0,
                    None,
                    std::ptr::null_mut(),
                );
            }
        }
    }
}

//! The camera node's logic (`agvloc camera stream --publish`): a [`Camera`] in, `camera/frame`
//! out, with the clock passed in.
//!
//! - **Times.** The device's frame timestamp is carried onto the host clock by a
//!   [`DeviceClockMapper`] fitted to the lower envelope of (arrival − device time): device
//!   timestamps give the spacing without the transport's jitter, arrivals give the epoch. The
//!   arrival is the first packet's (Aravis: the GVSP leader), which a global-shutter camera sends
//!   when its exposure ends plus a readout delay (`latency_us`, from the camera's datasheet;
//!   default 0). The device latches its timestamp at the start of the exposure (GenICam's
//!   frame start, [`Latch::ExposureStart`], the default) or at its end; the mapper is fitted
//!   to the arrival moved back to that instant (`arrival − latency − exposure` or
//!   `arrival − latency`), so that a changing exposure does not move the fit, and the frame is
//!   stamped at mid-exposure: `mapped + exposure / 2` or `mapped − exposure / 2`. Recorded
//!   frames carry their mid-exposure already.
//! - **Counted:** frames, incomplete frames (lost packets), dropped frames (gaps in the device's
//!   frame counter and the device's own count), late frames (published more than `late_ms`
//!   after their exposure), timeouts, reopenings, zero-copy and copied frames.
//! - **A lost camera** (an error, or no frame for `stall_ms`) is closed and reopened with
//!   backoff (0.5 s doubling to 8 s); meanwhile [`CameraNode::state`] says what it is doing.
//! - **Exposure control and the sensor window** run on the vision's results for each frame
//!   ([`CameraNode::on_vision`]).

use crate::exposure::{ExposureConfig, ExposureController};
use crate::window::{WindowConfig, WindowController};
use crate::{
    Applied, Camera, CameraError, FrameMeta, Grab, Pixels, Roi, Settings, PIXEL_FORMAT_MONO10,
    PIXEL_FORMAT_MONO12,
};
use crate::{Loans, WrittenFrame};
use agvloc_bus::clock::{DeviceClockConfig, DeviceClockMapper};
use agvloc_bus::payload::{FrameHeader, MsgHeader, PIXEL_FORMAT_MONO16};
use agvloc_bus::{ipc, FramePublisher};
use serde::Serialize;
use std::collections::VecDeque;
use std::time::Duration;

/// Where the node's frames go: the bus (`camera/frame`), or nowhere but the counters
/// ([`Discard`], `camera stream` without `--publish`).
pub trait FrameSink: Loans {
    /// Sends a frame written in place, without a copy.
    fn send_loan(&mut self, w: WrittenFrame, h: FrameHeader) -> Result<FrameHeader, CameraError>;
    /// Copies a frame's pixels once and sends them.
    fn publish(&mut self, h: FrameHeader, pixels: &[u8]) -> Result<FrameHeader, CameraError>;
}

impl FrameSink for FramePublisher<ipc::Service> {
    fn send_loan(&mut self, w: WrittenFrame, h: FrameHeader) -> Result<FrameHeader, CameraError> {
        Ok(agvloc_bus::SlicePublisher::send_loan(self, w, h)?)
    }
    fn publish(&mut self, h: FrameHeader, pixels: &[u8]) -> Result<FrameHeader, CameraError> {
        Ok(agvloc_bus::SlicePublisher::publish(self, h, pixels)?)
    }
}

/// A sink that keeps nothing: frames are numbered and counted, and the backend uses its own
/// buffers.
#[derive(Debug, Default)]
pub struct Discard {
    seq: u64,
}

impl Loans for Discard {
    fn loan(&mut self, _len: usize) -> Option<crate::Loan> {
        None
    }
}

impl FrameSink for Discard {
    fn send_loan(&mut self, _w: WrittenFrame, h: FrameHeader) -> Result<FrameHeader, CameraError> {
        self.publish(h, &[])
    }
    fn publish(&mut self, mut h: FrameHeader, _pixels: &[u8]) -> Result<FrameHeader, CameraError> {
        h.msg.seq = self.seq;
        self.seq += 1;
        Ok(h)
    }
}

/// Where in the exposure a camera latches its frame timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Latch {
    /// At the start of the exposure (GenICam frame start; most GigE Vision cameras).
    #[default]
    ExposureStart,
    /// At the end of the exposure (Aravis's fake cameras: when the frame is filled).
    ExposureEnd,
}

impl std::str::FromStr for Latch {
    type Err = String;
    /// `start` or `end`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "start" => Ok(Self::ExposureStart),
            "end" => Ok(Self::ExposureEnd),
            _ => Err(format!("timestamp latch `{s}`: start or end")),
        }
    }
}

/// Settings of the node.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NodeConfig {
    /// Where the camera latches its timestamps.
    pub latch: Latch,
    /// What to set on the camera at each (re)opening.
    pub settings: Settings,
    /// The exposure controller, if on.
    pub exposure: Option<ExposureConfig>,
    /// The sensor window, if on (its size; the sensor's size is read from the camera).
    pub window: Option<(u32, u32)>,
    /// From the end of the exposure to the first packet's arrival, µs (the camera's readout
    /// delay; 0 when unknown).
    pub latency_us: f64,
    /// A frame published later than this after its exposure is counted late, ms.
    pub late_ms: f64,
    /// No frame for this long: the camera is taken as lost and reopened, ms.
    pub stall_ms: f64,
    /// How long one [`CameraNode::step`] waits for a frame, ms.
    pub poll_ms: u64,
}

impl Default for NodeConfig {
    fn default() -> Self {
        Self {
            latch: Latch::default(),
            settings: Settings::default(),
            exposure: None,
            window: None,
            latency_us: 0.0,
            late_ms: 100.0,
            stall_ms: 2000.0,
            poll_ms: 100,
        }
    }
}

/// What the node counted since it started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Counters {
    /// Complete frames received.
    pub frames: u64,
    /// Frames published on the bus.
    pub published: u64,
    /// Of those, sent from the camera's own buffer without a copy.
    pub zero_copy: u64,
    /// Of those, copied once into the bus.
    pub copied: u64,
    /// Frames that arrived incomplete.
    pub incomplete: u64,
    /// Frames lost before they reached the host (counter gaps, the device's own count).
    pub dropped: u64,
    /// Frames published more than `late_ms` after their exposure.
    pub late: u64,
    /// Frames the bus refused (format, size).
    pub bad_frames: u64,
    /// Waits without a frame.
    pub timeouts: u64,
    /// Times the camera was reopened after it was lost.
    pub reopens: u64,
    /// Failed attempts to open it.
    pub open_failures: u64,
    /// Frames whose brightest LED was saturated (biased centroid).
    pub saturated_frames: u64,
    /// Exposure changes made by the controller.
    pub exposure_changes: u64,
    /// Sensor windows set.
    pub window_changes: u64,
}

impl Counters {
    /// Everything that went wrong (for `health`).
    pub fn errors(&self) -> u64 {
        self.incomplete
            + self.dropped
            + self.bad_frames
            + self.open_failures
            + self.saturated_frames
    }
}

/// What the node is doing.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum State {
    /// Opening the camera (attempt `attempt`, 1 the first), at host time `at_ns`.
    Opening {
        /// The attempt.
        attempt: u32,
        /// When.
        at_ns: u64,
        /// Why the last attempt failed.
        last_error: Option<String>,
    },
    /// Streaming.
    Streaming,
    /// The source has no more frames.
    Ended,
}

/// A published frame as the controllers need it: mid-exposure, exposure µs, and (when it was
/// measured) its brightest pixel and how many pixels are saturated.
type Recent = (u64, f64, Option<(f64, u64)>);

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// A frame was published with this header.
    Published(FrameHeader),
    /// Nothing arrived (a timeout, an incomplete frame).
    Idle,
    /// Waiting to reopen the camera: come back after this long.
    Wait(Duration),
    /// The source ended.
    Ended,
}

/// The camera node.
pub struct CameraNode<O>
where
    O: FnMut() -> Result<Box<dyn Camera>, CameraError>,
{
    open: O,
    config: NodeConfig,
    camera: Option<Box<dyn Camera>>,
    state: State,
    applied: Option<Applied>,
    mapper: DeviceClockMapper,
    exposure: Option<ExposureController>,
    window: Option<WindowController>,
    counters: Counters,
    last_frame_id: Option<u64>,
    last_frame_ns: u64,
    device_dropped: u64,
    /// (mid-exposure, exposure µs, brightest pixel and saturated pixels if measured) of the
    /// frames published lately.
    recent: VecDeque<Recent>,
    /// The exposure the camera started with, µs.
    start_exposure_us: Option<f64>,
    /// The blobs of the last frame the vision reported, waiting for its pose (or not).
    seq_gap_frames: u64,
    frames_since_open: u64,
    /// Openings and streams that failed in a row (the backoff's count).
    failures: u32,
    /// When the camera was last opened, host ns.
    opened_ns: u64,
    /// Frames left during which the window is not moved after the device refused one.
    window_pause: u32,
    /// Frames in a row in which the vision saw no LED.
    frames_without_leds: u64,
    /// The brightest pixel of a frame, sampled once a second, DN; and when.
    peak: Option<(u64, f64)>,
}

fn backoff(attempt: u32) -> Duration {
    Duration::from_millis((500u64 << attempt.saturating_sub(1).min(4)).min(8000))
}

impl<O> CameraNode<O>
where
    O: FnMut() -> Result<Box<dyn Camera>, CameraError>,
{
    /// A node that opens its camera with `open` (at the first step).
    pub fn new(config: NodeConfig, open: O) -> Result<Self, String> {
        config.settings.validate()?;
        if let Some(e) = &config.exposure {
            e.validate()?;
        }
        if let Some((w, h)) = config.window {
            if w < 16 || h < 16 {
                return Err(format!("sensor window {w}×{h}: at least 16×16 pixels"));
            }
        }
        for (what, v) in [
            ("latency", config.latency_us),
            ("late", config.late_ms),
            ("stall", config.stall_ms),
        ] {
            if !(v.is_finite() && (0.0..=3.6e9).contains(&v)) {
                return Err(format!("{what} {v} must be finite and ≥ 0"));
            }
        }
        Ok(Self {
            open,
            exposure: config.exposure.map(ExposureController::new),
            config,
            camera: None,
            state: State::Opening {
                attempt: 1,
                at_ns: 0,
                last_error: None,
            },
            applied: None,
            mapper: DeviceClockMapper::new(DeviceClockConfig {
                ticks_per_s: 1e9,
                wrap_ticks: 1 << 62,
                window_s: 20.0,
                max_drift_ppm: 500.0,
                reset_threshold_s: 1.0,
            }),
            window: None,
            counters: Counters::default(),
            last_frame_id: None,
            last_frame_ns: 0,
            device_dropped: 0,
            recent: VecDeque::new(),
            seq_gap_frames: 0,
            frames_since_open: 0,
            failures: 0,
            opened_ns: 0,
            window_pause: 0,
            frames_without_leds: 0,
            start_exposure_us: None,
            peak: None,
        })
    }

    /// What the node is doing.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        let mut c = self.counters;
        c.dropped = self.seq_gap_frames + self.device_dropped;
        if let Some(e) = &self.exposure {
            c.exposure_changes = e.changes;
            c.saturated_frames = e.saturated_frames;
        }
        if let Some(w) = &self.window {
            c.window_changes = w.moves;
        }
        c
    }

    /// What the camera accepted at its last opening.
    pub fn applied(&self) -> Option<&Applied> {
        self.applied.as_ref()
    }

    /// The camera, while open.
    pub fn camera(&mut self) -> Option<&mut (dyn Camera + 'static)> {
        self.camera.as_deref_mut()
    }

    /// The sensor window in use.
    pub fn window(&self) -> Option<Roi> {
        self.window.as_ref().map(WindowController::current)
    }

    /// The brightest pixel of a recent frame (sampled once a second), DN of its format.
    pub fn peak_dn(&self) -> Option<f64> {
        self.peak.map(|(_, p)| p)
    }

    /// The exposure the controller set last, µs.
    pub fn exposure_us(&self) -> Option<f64> {
        self.config.settings.exposure_us
    }

    fn close(&mut self, now_ns: u64, error: String) {
        if let Some(mut c) = self.camera.take() {
            c.stop();
        }
        tracing::warn!("camera: lost ({error}); reopening");
        self.counters.reopens += 1;
        // A camera that streamed for a while is reopened at once; one that failed soon after
        // opening (or gave no frame) keeps backing off, counting with the failed openings.
        let healthy = self.frames_since_open > 0
            && now_ns.saturating_sub(self.opened_ns) as f64 >= self.config.stall_ms * 1e6;
        let (attempt, at_ns) = if healthy {
            self.failures = 0;
            (1, now_ns)
        } else {
            self.failures = self.failures.saturating_add(1);
            let wait = backoff(self.failures);
            (self.failures + 1, now_ns + wait.as_nanos() as u64)
        };
        self.state = State::Opening {
            attempt,
            at_ns,
            last_error: Some(error),
        };
    }

    fn try_open(&mut self, publisher: &mut dyn FrameSink) -> Result<(), CameraError> {
        let mut cam = (self.open)()?;
        let applied = cam.configure(&self.config.settings)?;
        for w in &applied.warnings {
            tracing::warn!("camera: {w}");
        }
        if self.window.is_none() {
            if let Some((w, h)) = self.config.window {
                let (w, h) = (w.min(applied.sensor_width), h.min(applied.sensor_height));
                let wc = WindowConfig {
                    sensor_width: applied.sensor_width,
                    sensor_height: applied.sensor_height,
                    width: w,
                    height: h,
                    margin_px: (w.min(h) / 10).max(8).min((w.min(h) / 2).saturating_sub(1)),
                    lost_frames: 3,
                    align: 8,
                };
                wc.validate().map_err(|e| CameraError::Feature {
                    device: cam.info().id,
                    feature: "sensor window".into(),
                    reason: e,
                })?;
                self.window = Some(WindowController::new(wc));
            }
        }
        // The device's own values, whatever the controllers thought before the reopening.
        if let Some(w) = self.window.as_mut() {
            w.device_set(applied.roi);
        }
        if let Some(e) = self.exposure.as_mut() {
            // The band in the units the vision measures peaks in: Mono10/12 are widened to
            // 16 bits before publishing.
            e.set_full_scale(
                full_scale(applied.pixel_format),
                dark_dn(applied.pixel_format),
            );
            e.device_set(applied.exposure_us);
            if applied.exposure_us > 0.0 {
                self.start_exposure_us.get_or_insert(applied.exposure_us);
            }
        }
        cam.start(publisher)?;
        self.applied = Some(applied);
        self.camera = Some(cam);
        Ok(())
    }

    /// One step: opens the camera when due, or waits up to `poll_ms` for a frame and
    /// publishes it. `now_ns` is the host time.
    pub fn step(
        &mut self,
        now_ns: u64,
        publisher: &mut dyn FrameSink,
    ) -> Result<Step, CameraError> {
        match self.state.clone() {
            State::Ended => Ok(Step::Ended),
            State::Opening {
                attempt,
                at_ns,
                last_error,
            } => {
                if now_ns < at_ns {
                    return Ok(Step::Wait(
                        Duration::from_nanos(at_ns - now_ns).min(Duration::from_millis(100)),
                    ));
                }
                match self.try_open(publisher) {
                    Ok(()) => {
                        if let Some(e) = last_error {
                            tracing::info!("camera: open again after {e}");
                        }
                        self.state = State::Streaming;
                        self.last_frame_ns = now_ns;
                        self.last_frame_id = None;
                        self.frames_since_open = 0;
                        self.opened_ns = now_ns;
                    }
                    Err(e) => {
                        self.counters.open_failures += 1;
                        self.failures = self.failures.saturating_add(1);
                        let wait = backoff(self.failures.max(attempt));
                        tracing::warn!("camera: cannot open ({e}); next try in {wait:?}");
                        self.state = State::Opening {
                            attempt: attempt + 1,
                            at_ns: now_ns + wait.as_nanos() as u64,
                            last_error: Some(e.to_string()),
                        };
                        return Ok(Step::Wait(wait.min(Duration::from_millis(100))));
                    }
                }
                Ok(Step::Idle)
            }
            State::Streaming => self.stream_step(now_ns, publisher),
        }
    }

    fn stream_step(
        &mut self,
        now_ns: u64,
        publisher: &mut dyn FrameSink,
    ) -> Result<Step, CameraError> {
        let Some(mut cam) = self.camera.take() else {
            self.close(now_ns, "no camera".into());
            return Ok(Step::Idle);
        };
        let (step, lost) = self.handle(&mut *cam, now_ns, publisher);
        self.camera = Some(cam);
        if let Some(reason) = lost {
            self.close(now_ns, reason);
        }
        Ok(step)
    }

    /// One frame (or none) from `cam`; the second value, if any, says why the camera is lost.
    fn handle(
        &mut self,
        cam: &mut dyn Camera,
        now_ns: u64,
        publisher: &mut dyn FrameSink,
    ) -> (Step, Option<String>) {
        let poll = Duration::from_millis(self.config.poll_ms);
        let grab = cam.next(poll, publisher);
        let (meta, pixels) = match grab {
            Err(e) => return (Step::Idle, Some(e.to_string())),
            Ok(Grab::End) => {
                self.state = State::Ended;
                return (Step::Ended, None);
            }
            Ok(Grab::Timeout) => {
                self.counters.timeouts += 1;
                return (Step::Idle, self.stalled(now_ns));
            }
            Ok(Grab::Incomplete { frame_id, reason }) => {
                self.counters.incomplete += 1;
                tracing::debug!("camera: frame {frame_id} incomplete: {reason}");
                self.note_frame_id(frame_id);
                return (Step::Idle, self.stalled(now_ns));
            }
            Ok(Grab::Frame(meta, pixels)) => (meta, pixels),
        };
        self.counters.frames += 1;
        self.frames_since_open += 1;
        self.last_frame_ns = now_ns;
        self.note_frame_id(meta.frame_id);
        let header = self.header(&meta);
        // The exposure controller needs each frame's brightest pixel (a frame so bright that
        // the vision finds no LED in it says so only through it); otherwise once a second.
        let frame_peak = if self.exposure.is_some()
            || self
                .peak
                .is_none_or(|(t, _)| now_ns.saturating_sub(t) >= 1_000_000_000)
        {
            let p = peak_dn(pixels.bytes(), meta.pixel_format);
            self.peak = Some((now_ns, p.0));
            Some(p)
        } else {
            None
        };
        let mut zero_copy = false;
        let sent = match pixels {
            Pixels::Loaned(w) if header.pixel_format == meta.pixel_format => {
                zero_copy = true;
                publisher.send_loan(w, header)
            }
            p => {
                let (_, bytes) = crate::published_pixels(meta.pixel_format, p.bytes());
                publisher.publish(header, &bytes)
            }
        };
        self.device_dropped = cam.dropped();
        match sent {
            Ok(h) => {
                self.counters.published += 1;
                if zero_copy {
                    self.counters.zero_copy += 1;
                } else {
                    self.counters.copied += 1;
                }
                // Published this long after the exposure (a sink that stamps no publish time:
                // arrival).
                let out_ns = h.msg.t_publish_ns.max(meta.host_rx_ns);
                let latency_ns = out_ns.saturating_sub(h.msg.t_event_ns);
                if latency_ns as f64 > self.config.late_ms * 1e6 {
                    self.counters.late += 1;
                }
                self.recent
                    .push_back((h.msg.t_event_ns, meta.exposure_us, frame_peak));
                while self.recent.len() > 64 {
                    self.recent.pop_front();
                }
                (Step::Published(h), None)
            }
            Err(e) => {
                self.counters.bad_frames += 1;
                tracing::warn!("camera: frame {} not published: {e}", meta.frame_id);
                (Step::Idle, None)
            }
        }
    }

    fn stalled(&self, now_ns: u64) -> Option<String> {
        let quiet_ns = now_ns.saturating_sub(self.last_frame_ns);
        (quiet_ns as f64 > self.config.stall_ms * 1e6)
            .then(|| format!("no frame for {:.1} s", quiet_ns as f64 * 1e-9))
    }

    fn note_frame_id(&mut self, id: u64) {
        if id == 0 {
            return;
        }
        if let Some(last) = self.last_frame_id {
            // GigE Vision block ids are 16 bits (0 skipped): a gap is counted modulo that.
            let gap = if id > last {
                id - last - 1
            } else if (65_000..=65_535).contains(&last) && id < 1000 {
                (65_535 - last) + (id - 1)
            } else {
                0
            };
            if gap < 10_000 {
                self.seq_gap_frames += gap;
            }
        }
        self.last_frame_id = Some(id);
    }

    /// The bus header of a frame: mid-exposure on the host clock, its window and settings.
    pub fn header(&mut self, m: &FrameMeta) -> FrameHeader {
        let exposure_ns = if m.exposure_us.is_finite() {
            (m.exposure_us.max(0.0) * 1e3).min(1e10) as u64
        } else {
            0
        };
        let latency_ns = (self.config.latency_us * 1e3) as u64;
        let device = m.device_ns;
        let t_event_ns = if m.mid_exposure {
            match device {
                Some(d) => self.mapper.map(d, m.host_rx_ns),
                None => m.host_rx_ns,
            }
        } else {
            let end = m.host_rx_ns.saturating_sub(latency_ns);
            match (device, self.config.latch) {
                (None, _) => end.saturating_sub(exposure_ns / 2),
                (Some(d), Latch::ExposureStart) => {
                    let start = self.mapper.map(d, end.saturating_sub(exposure_ns));
                    start + exposure_ns / 2
                }
                (Some(d), Latch::ExposureEnd) => {
                    self.mapper.map(d, end).saturating_sub(exposure_ns / 2)
                }
            }
        };
        let pixel_format = match m.pixel_format {
            PIXEL_FORMAT_MONO10 | PIXEL_FORMAT_MONO12 => PIXEL_FORMAT_MONO16,
            p => p,
        };
        let finite = |v: f64| if v.is_finite() { v as f32 } else { 0.0 };
        FrameHeader {
            msg: MsgHeader {
                seq: 0,
                t_event_ns,
                t_publish_ns: 0,
            },
            width: m.roi.width,
            height: m.roi.height,
            pixel_format,
            exposure_us: finite(m.exposure_us),
            gain_db: finite(m.gain_db),
            camera_frame_id: (m.frame_id & u64::from(u32::MAX)) as u32,
            offset_x_px: m.roi.x,
            offset_y_px: m.roi.y,
        }
    }

    /// What the vision made of the frame exposed at `t_ns`: the blobs it found (centres in
    /// sensor pixels, peaks in DN) and whether it got a pose from them. Runs the exposure
    /// controller and the sensor window.
    pub fn on_vision(
        &mut self,
        t_ns: u64,
        blobs: &[(f64, f64, f64)],
        pose: bool,
        publisher: &mut dyn FrameSink,
    ) -> Result<(), CameraError> {
        let frame = self.recent.iter().find(|(t, _, _)| *t == t_ns).copied();
        if let (Some(ctl), Some((_, frame_exposure, frame_peak))) = (self.exposure.as_mut(), frame)
        {
            let blob_peak = blobs
                .iter()
                .map(|b| b.2)
                .fold(None, |m: Option<f64>, p| Some(m.map_or(p, |m| m.max(p))));
            // No LED found in a frame with many saturated pixels: the LEDs have bloomed past
            // what the detector accepts (a hot pixel or two do not count).
            let bloomed = frame_peak
                .filter(|(_, saturated)| *saturated >= BLOOMED_PIXELS)
                .map(|(p, _)| p);
            let peak = blob_peak.or(bloomed);
            self.frames_without_leds = if peak.is_some() {
                0
            } else {
                self.frames_without_leds + 1
            };
            let mut d = ctl.frame(frame_exposure, peak);
            // Long without any LED (the target hidden, or too dim to detect at a short
            // exposure): back to the exposure the node started with.
            if self.frames_without_leds == SEARCH_AFTER_FRAMES {
                if let Some(start) = self.start_exposure_us {
                    if (start - frame_exposure).abs() > 0.01 * start {
                        d.set_us = Some(start);
                    }
                }
            }
            if let (Some(us), Some(cam)) = (d.set_us, self.camera.as_mut()) {
                match cam.set_exposure_us(us) {
                    Ok(set) => {
                        ctl.device_set(set);
                        self.config.settings.exposure_us = Some(set);
                        tracing::debug!("camera: exposure {set:.0} µs ({:?})", d.reason);
                    }
                    Err(e) => {
                        // Nothing changed on the device: the controller goes on from there.
                        ctl.device_set(frame_exposure);
                        tracing::warn!("camera: cannot set the exposure: {e}");
                    }
                }
            }
        }
        let centres: Vec<(f64, f64)> = blobs.iter().map(|b| (b.0, b.1)).collect();
        if self.window_pause > 0 {
            self.window_pause -= 1;
            return Ok(());
        }
        let (Some(w), Some(cam)) = (self.window.as_mut(), self.camera.as_mut()) else {
            return Ok(());
        };
        if let Some(roi) = w.frame(&centres, pose) {
            match cam.set_window(roi, publisher) {
                Ok(set) => {
                    w.device_set(set);
                    self.config.settings.roi = Some(set);
                    // A new window may restart the stream and the device's frame counter.
                    self.last_frame_id = None;
                }
                Err(CameraError::Unsupported(why)) => {
                    tracing::warn!("camera: no sensor window ({why}): the full frame is read");
                    self.window = None;
                }
                Err(e) => {
                    tracing::warn!("camera: cannot set the sensor window {roi:?}: {e}; trying again in 25 frames");
                    self.window_pause = 25;
                }
            }
        }
        Ok(())
    }

    /// Stops the camera.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.camera.take() {
            c.stop();
        }
    }
}

/// The brightest pixel of a frame.
/// The bits of a format's values and how far they are shifted to 16 bits when published.
fn bits(format: u32) -> (u32, u32) {
    match format {
        PIXEL_FORMAT_MONO10 => (10, 6),
        PIXEL_FORMAT_MONO12 => (12, 4),
        PIXEL_FORMAT_MONO16 => (16, 0),
        _ => (8, 0),
    }
}

/// Full scale of a format as published (Mono10/12 widened), DN.
fn full_scale(format: u32) -> f64 {
    let (b, shift) = bits(format);
    f64::from(((1u32 << b) - 1) << shift)
}

/// The dark level (4 DN of 8 bits) in a format's published units.
fn dark_dn(format: u32) -> f64 {
    4.0 * (full_scale(format) + 1.0) / 256.0
}

/// The brightest pixel of a frame, in its published units, and how many pixels are saturated.
fn peak_dn(bytes: &[u8], format: u32) -> (f64, u64) {
    if crate::bytes_per_pixel(format) == Some(2) {
        let (b, shift) = bits(format);
        let top = ((1u32 << b) - 1) as u16;
        let (mut max, mut sat) = (0u16, 0u64);
        for px in bytes.chunks_exact(2) {
            let v = u16::from_le_bytes([px[0], px[1]]).min(top);
            max = max.max(v);
            sat += u64::from(v == top);
        }
        (f64::from(u32::from(max) << shift), sat)
    } else {
        let (mut max, mut sat) = (0u8, 0u64);
        for &v in bytes {
            max = max.max(v);
            sat += u64::from(v == 255);
        }
        (f64::from(max), sat)
    }
}

/// Saturated pixels (without any LED found) that mean bloomed LEDs rather than a hot pixel.
const BLOOMED_PIXELS: u64 = 20;
/// Frames in a row without any LED after which the exposure goes back to its start.
const SEARCH_AFTER_FRAMES: u64 = 50;

/// 10- or 12-bit values in 16-bit containers → full-scale 16-bit (shifted left by `shift`).
pub(crate) fn widen(bytes: &[u8], shift: u32) -> Vec<u8> {
    bytes
        .chunks_exact(2)
        .flat_map(|b| (u16::from_le_bytes([b[0], b[1]]) << shift).to_le_bytes())
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::{DeviceInfo, Loans};
    use agvloc_bus::payload::PIXEL_FORMAT_MONO8;
    use std::sync::{Arc, Mutex};

    /// What a scripted camera does at each `next()`.
    enum Item {
        Frame(FrameMeta),
        Incomplete(u64),
        Timeout,
        Fail,
        End,
    }

    /// What the scripted cameras were told, shared with the test.
    #[derive(Default)]
    struct Log {
        configured: Vec<Settings>,
        exposures: Vec<f64>,
        windows: Vec<Roi>,
    }

    struct Scripted {
        items: std::collections::VecDeque<Item>,
        pixels: Vec<u8>,
        log: Arc<Mutex<Log>>,
    }

    impl Camera for Scripted {
        fn info(&self) -> DeviceInfo {
            DeviceInfo {
                id: "scripted".into(),
                backend: "test".into(),
                vendor: String::new(),
                model: String::new(),
                serial: String::new(),
                firmware: String::new(),
                address: String::new(),
                protocol: String::new(),
            }
        }
        fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError> {
            self.log.lock().unwrap().configured.push(s.clone());
            Ok(Applied {
                roi: s.roi.unwrap_or(Roi::full(64, 48)),
                sensor_width: 64,
                sensor_height: 48,
                pixel_format: PIXEL_FORMAT_MONO8,
                ..Applied::default()
            })
        }
        fn start(&mut self, _l: &mut dyn Loans) -> Result<(), CameraError> {
            Ok(())
        }
        fn next(&mut self, _t: Duration, _l: &mut dyn Loans) -> Result<Grab<'_>, CameraError> {
            match self.items.pop_front() {
                Some(Item::Frame(m)) => {
                    self.pixels = vec![7; (m.roi.width * m.roi.height) as usize];
                    Ok(Grab::Frame(m, Pixels::Borrowed(&self.pixels)))
                }
                Some(Item::Incomplete(id)) => Ok(Grab::Incomplete {
                    frame_id: id,
                    reason: "MissingPackets".into(),
                }),
                Some(Item::Timeout) | None => Ok(Grab::Timeout),
                Some(Item::Fail) => Err(CameraError::Device {
                    device: "scripted".into(),
                    reason: "unplugged".into(),
                }),
                Some(Item::End) => Ok(Grab::End),
            }
        }
        fn stop(&mut self) {}
        fn set_exposure_us(&mut self, us: f64) -> Result<f64, CameraError> {
            self.log.lock().unwrap().exposures.push(us);
            Ok(us)
        }
        fn set_window(&mut self, roi: Roi, _l: &mut dyn Loans) -> Result<Roi, CameraError> {
            self.log.lock().unwrap().windows.push(roi);
            Ok(roi)
        }
    }

    const MS: u64 = 1_000_000;

    fn frame(id: u64, device_ns: u64, host_rx_ns: u64) -> Item {
        Item::Frame(FrameMeta {
            device_ns: Some(device_ns),
            host_rx_ns,
            frame_id: id,
            roi: Roi::full(64, 48),
            pixel_format: PIXEL_FORMAT_MONO8,
            exposure_us: 2000.0,
            gain_db: 0.0,
            mid_exposure: false,
        })
    }

    type Opener = Box<dyn FnMut() -> Result<Box<dyn Camera>, CameraError>>;

    /// A node whose opening `k` gives camera `k` of `cameras` (`None`: the opening fails).
    fn node(
        config: NodeConfig,
        cameras: Vec<Option<Vec<Item>>>,
    ) -> (CameraNode<Opener>, Arc<Mutex<Log>>) {
        let log = Arc::new(Mutex::new(Log::default()));
        let l = log.clone();
        let mut cameras: std::collections::VecDeque<_> = cameras.into();
        let open = move || -> Result<Box<dyn Camera>, CameraError> {
            match cameras.pop_front().flatten() {
                Some(items) => Ok(Box::new(Scripted {
                    items: items.into(),
                    pixels: Vec::new(),
                    log: l.clone(),
                })),
                None => Err(CameraError::NotFound("scripted".into())),
            }
        };
        (
            CameraNode::new(config, Box::new(open) as Opener).unwrap(),
            log,
        )
    }

    #[test]
    fn frames_are_stamped_at_mid_exposure_and_gaps_and_late_frames_counted() {
        // Device times 40 ms apart from 1 s; received 5 ms later (the fastest), or more.
        let items = vec![
            frame(1, 1000 * MS, 5000 * MS + 5 * MS),
            frame(2, 1040 * MS, 5040 * MS + 9 * MS),
            frame(3, 1080 * MS, 5080 * MS + 5 * MS),
            Item::Incomplete(4),
            frame(6, 1200 * MS, 5200 * MS + 205 * MS),
            Item::End,
        ];
        let config = NodeConfig {
            latency_us: 500.0,
            ..NodeConfig::default()
        };
        let (mut n, _) = node(config, vec![Some(items)]);
        let mut sink = Discard::default();
        let mut stamps = Vec::new();
        for k in 0..20 {
            match n.step(4000 * MS + k * 40 * MS, &mut sink).unwrap() {
                Step::Published(h) => stamps.push(h.msg.t_event_ns),
                Step::Ended => break,
                _ => {}
            }
        }
        // The arrival's lower envelope is device + 4 s + 5 ms; the exposure's middle is 1 ms
        // (half of 2 ms) and the readout 0.5 ms before the data arrives.
        let expect = |dev: u64| dev + 4000 * MS + 5 * MS - MS - MS / 2;
        assert_eq!(stamps[0], expect(1000 * MS));
        assert_eq!(stamps[2], expect(1080 * MS));
        // The second frame was received late, but its stamp is on the device's clock.
        assert_eq!(stamps[1], expect(1040 * MS));
        let c = n.counters();
        assert_eq!((c.frames, c.published, c.copied, c.zero_copy), (4, 4, 4, 0));
        assert_eq!(c.incomplete, 1);
        assert_eq!(c.dropped, 1, "frame 5 never came");
        assert_eq!(
            c.late, 1,
            "frame 6 reached the host 205 ms after its exposure"
        );
        assert_eq!(n.state(), &State::Ended);
    }

    #[test]
    fn a_lost_camera_is_reopened_with_backoff_and_its_settings_again() {
        let config = NodeConfig {
            settings: Settings {
                exposure_us: Some(1500.0),
                ..Settings::default()
            },
            stall_ms: 1000.0,
            ..NodeConfig::default()
        };
        // A camera that streams one frame then fails; two failed openings; a camera that
        // stalls; one that works.
        let cameras = vec![
            Some(vec![frame(1, 0, MS), Item::Fail]),
            None,
            None,
            Some(vec![frame(1, 0, MS), Item::Timeout]),
            Some(vec![frame(1, 0, MS), frame(2, 40 * MS, 41 * MS), Item::End]),
        ];
        let (mut n, log) = node(config, cameras);
        let mut sink = Discard::default();
        let mut now = 0u64;
        let mut states = Vec::new();
        let mut waits = 0;
        for _ in 0..400 {
            let step = n.step(now, &mut sink).unwrap();
            waits += u32::from(matches!(step, Step::Wait(_)));
            states.push(n.state().clone());
            if step == Step::Ended {
                break;
            }
            now += 50 * MS;
        }
        let c = n.counters();
        assert_eq!(n.state(), &State::Ended);
        assert_eq!(c.open_failures, 2);
        assert_eq!(c.reopens, 2, "after the failure and after the stall");
        assert!(
            waits >= 2,
            "the failed openings were backed off: {waits} waits"
        );
        assert_eq!(c.published, 4);
        assert!(states.iter().any(|s| matches!(s,
            State::Opening { attempt: 3, last_error: Some(e), .. } if e.contains("scripted"))));
        // Every opening got the settings (and the backoff made the second and third wait).
        let log = log.lock().unwrap();
        assert_eq!(log.configured.len(), 3);
        assert!(log.configured.iter().all(|s| s.exposure_us == Some(1500.0)));
    }

    #[test]
    fn exposure_and_window_follow_what_the_vision_saw() {
        let config = NodeConfig {
            exposure: Some(ExposureConfig::default()),
            window: Some((32, 24)),
            ..NodeConfig::default()
        };
        let items = (1..=4)
            .map(|k| frame(k, k * 40 * MS, k * 40 * MS + MS))
            .collect();
        let (mut n, log) = node(config, vec![Some(items)]);
        let mut sink = Discard::default();
        let mut stamps = Vec::new();
        for k in 0..10 {
            if let Step::Published(h) = n.step(k * 40 * MS, &mut sink).unwrap() {
                stamps.push(h.msg.t_event_ns);
            }
        }
        assert_eq!(stamps.len(), 4);
        // Frame 1: a saturated LED, a pose: the exposure halves and the window closes in.
        let blobs = [(30.0, 20.0, 255.0), (36.0, 24.0, 200.0)];
        n.on_vision(stamps[0], &blobs, true, &mut sink).unwrap();
        // Frames 2–4: no pose: after three the window opens again.
        for t in &stamps[1..] {
            n.on_vision(*t, &[], false, &mut sink).unwrap();
        }
        let log = log.lock().unwrap();
        assert_eq!(log.exposures, vec![1000.0]);
        assert_eq!(log.windows.len(), 2, "{:?}", log.windows);
        let w = log.windows[0];
        assert_eq!((w.width, w.height), (32, 24));
        assert!(w.x <= 30 && w.x + w.width >= 36, "{w:?}");
        assert_eq!(log.windows[1], Roi::full(64, 48));
        let c = n.counters();
        assert_eq!(c.exposure_changes, 1);
        assert_eq!(c.saturated_frames, 1);
    }

    #[test]
    fn backoff_doubles_to_eight_seconds() {
        let b: Vec<u64> = (1..8).map(|a| backoff(a).as_millis() as u64).collect();
        assert_eq!(b, vec![500, 1000, 2000, 4000, 8000, 8000, 8000]);
    }

    #[test]
    fn mono10_and_12_are_widened_to_full_scale() {
        assert_eq!(widen(&[0xff, 0x03], 6), vec![0xc0, 0xff]);
        assert_eq!(widen(&[0xff, 0x0f], 4), vec![0xf0, 0xff]);
    }
}

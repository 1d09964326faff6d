//! Recorded `camera/frame` messages (an MCAP file of `agvloc record`, `sim --record` or the black
//! box) as a camera: the frames in order, at their recorded spacing (or as fast as asked for),
//! each with its recorded mid-exposure time as the device time, its window, exposure and gain.
//! Other channels are skipped. A recording whose frame layout is not this build's is refused.

use crate::sequence::Pacer;
use crate::{
    file_err, Applied, Camera, CameraError, DeviceInfo, FileOptions, FrameMeta, Grab, Loans,
    Pixels, Roi, Settings,
};
use agvloc_bus::clock::Clock;
use agvloc_bus::payload::FrameHeader;
use agvloc_bus::topic::{CameraFrameTopic, SliceTopic};
use agvloc_bus::wire::{Wire, WireField};
use agvloc_record::Reader;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Recorded frames as a camera.
pub struct RecordedFrames {
    path: PathBuf,
    topic: &'static str,
    reader: Reader,
    looped: bool,
    pacer: Pacer,
    pending: Option<(FrameHeader, Vec<u8>)>,
    pixels: Vec<u8>,
    first: Option<FrameHeader>,
    /// Frames handed out.
    frames: u64,
    /// Offset added to the device times of a looped recording's later laps, ns.
    lap_ns: u64,
    last_t_ns: u64,
}

impl RecordedFrames {
    /// Opens `path` and reads up to its first frame.
    pub fn open(
        path: &Path,
        options: &FileOptions,
        clock: Arc<dyn Clock>,
    ) -> Result<Self, CameraError> {
        let reader = Reader::open(path).map_err(|e| file_err(path, e.to_string()))?;
        let mut s = Self {
            path: path.to_owned(),
            topic: options.frames_topic.unwrap_or(CameraFrameTopic::NAME),
            reader,
            looped: options.looped,
            pacer: Pacer::new(clock, options.as_fast_as_possible),
            pending: None,
            pixels: Vec::new(),
            first: None,
            frames: 0,
            lap_ns: 0,
            last_t_ns: 0,
        };
        s.pending = s.read_frame()?;
        let Some((h, _)) = &s.pending else {
            return Err(file_err(path, format!("holds no {} messages", s.topic)));
        };
        s.first = Some(*h);
        Ok(s)
    }

    /// The next recorded frame, skipping other channels.
    fn read_frame(&mut self) -> Result<Option<(FrameHeader, Vec<u8>)>, CameraError> {
        let expected = agvloc_bus::dynamic::schema_json(CameraFrameTopic::NAME)
            .map_err(|e| file_err(&self.path, e.to_string()))?
            .to_string();
        for m in self.reader.by_ref() {
            let m = m.map_err(|e| file_err(&self.path, e.to_string()))?;
            if m.channel.topic != self.topic {
                continue;
            }
            if let Some(s) = &m.channel.schema {
                if s.data != expected.as_bytes() {
                    return Err(file_err(
                        &self.path,
                        format!(
                            "its {} messages have another layout than this agvloc's \
                             (recorded by another version; docs/recording.md)",
                            self.topic
                        ),
                    ));
                }
            }
            let n = FrameHeader::WIRE_LEN;
            if m.data.len() < n {
                return Err(file_err(
                    &self.path,
                    format!(
                        "{} message {} is {} bytes, shorter than its header",
                        self.topic,
                        m.sequence,
                        m.data.len()
                    ),
                ));
            }
            let h = FrameHeader::from_wire(&m.data[..n]).map_err(|e| {
                file_err(
                    &self.path,
                    format!("{} message {}: {e}", self.topic, m.sequence),
                )
            })?;
            let pixels = m.data[n..].to_vec();
            CameraFrameTopic::check(&h, pixels.len()).map_err(|e| {
                file_err(
                    &self.path,
                    format!("{} message {}: {e}", self.topic, m.sequence),
                )
            })?;
            return Ok(Some((h, pixels)));
        }
        Ok(None)
    }
}

impl Camera for RecordedFrames {
    fn info(&self) -> DeviceInfo {
        DeviceInfo {
            id: format!("replay:{}", self.path.display()),
            backend: "replay".into(),
            vendor: "agvloc".into(),
            model: "recorded frames".into(),
            serial: String::new(),
            firmware: String::new(),
            address: self.path.display().to_string(),
            protocol: "file".into(),
        }
    }

    fn configure(&mut self, s: &Settings) -> Result<Applied, CameraError> {
        s.validate().map_err(|e| file_err(&self.path, e))?;
        let h = self.first.unwrap_or_default();
        let mut a = Applied {
            pixel_format: h.pixel_format,
            pixel_format_name: crate::pixel_format_name(h.pixel_format)
                .unwrap_or("?")
                .into(),
            roi: Roi {
                x: h.offset_x_px,
                y: h.offset_y_px,
                width: h.width,
                height: h.height,
            },
            sensor_width: h.offset_x_px.saturating_add(h.width),
            sensor_height: h.offset_y_px.saturating_add(h.height),
            exposure_us: f64::from(h.exposure_us),
            gain_db: f64::from(h.gain_db),
            payload_bytes: h.frame_bytes().unwrap_or(0),
            ..Applied::default()
        };
        if s != &Settings::default() {
            a.warnings.push(
                "recorded frames are replayed as they were recorded: settings ignored".into(),
            );
        }
        Ok(a)
    }

    fn start(&mut self, _loans: &mut dyn Loans) -> Result<(), CameraError> {
        Ok(())
    }

    fn next(&mut self, timeout: Duration, _loans: &mut dyn Loans) -> Result<Grab<'_>, CameraError> {
        if self.pending.is_none() {
            // A recording cut short (a power cut) or damaged ends there: what was read is
            // what there is.
            self.pending = match self.read_frame() {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!("camera: {e}; the recording ends here");
                    return Ok(Grab::End);
                }
            };
        }
        if self.pending.is_none() && self.looped && self.frames > 0 {
            self.reader =
                Reader::open(&self.path).map_err(|e| file_err(&self.path, e.to_string()))?;
            let first = self.first.map_or(0, |h| h.msg.t_event_ns);
            self.lap_ns = self
                .last_t_ns
                .saturating_add(40_000_000)
                .saturating_sub(first);
            self.pending = self.read_frame()?;
        }
        let Some((h, _)) = &self.pending else {
            return Ok(Grab::End);
        };
        let t_ns = h.msg.t_event_ns.saturating_add(self.lap_ns);
        if !self.pacer.wait(t_ns, timeout) {
            return Ok(Grab::Timeout);
        }
        let Some((h, pixels)) = self.pending.take() else {
            return Ok(Grab::End);
        };
        self.frames += 1;
        self.last_t_ns = t_ns;
        self.pixels = pixels;
        Ok(Grab::Frame(
            FrameMeta {
                device_ns: Some(t_ns),
                host_rx_ns: self.pacer.now_ns(),
                frame_id: u64::from(h.camera_frame_id),
                roi: Roi {
                    x: h.offset_x_px,
                    y: h.offset_y_px,
                    width: h.width,
                    height: h.height,
                },
                pixel_format: h.pixel_format,
                exposure_us: f64::from(h.exposure_us),
                gain_db: f64::from(h.gain_db),
                mid_exposure: true,
            },
            Pixels::Borrowed(&self.pixels),
        ))
    }

    fn stop(&mut self) {}

    fn set_exposure_us(&mut self, _us: f64) -> Result<f64, CameraError> {
        Ok(self.first.map_or(0.0, |h| f64::from(h.exposure_us)))
    }

    fn set_window(&mut self, _roi: Roi, _loans: &mut dyn Loans) -> Result<Roi, CameraError> {
        Err(CameraError::Unsupported(
            "recorded frames are replayed as recorded: no sensor window".into(),
        ))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::NoLoans;
    use agvloc_bus::clock::ManualClock;
    use agvloc_bus::payload::{MsgHeader, PIXEL_FORMAT_MONO8};
    use agvloc_record::{bus_channel, Recorder, RecorderOptions};

    /// A recording's path in a scratch directory of its own (removed when that is dropped).
    fn recording(tag: &str) -> (crate::scratch::Scratch, PathBuf) {
        let d = crate::scratch::scratch_dir(&format!("replay-{tag}"));
        let path = d.join("frames.mcap");
        (d, path)
    }

    #[test]
    fn recorded_frames_come_back_with_their_windows_times_and_settings() {
        let (_path_dir, path) = recording("ok");
        let mut r = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let frames = r
            .add_channel(&bus_channel("camera/frame").unwrap())
            .unwrap();
        let other = r
            .add_channel(&bus_channel("platform/state").unwrap())
            .unwrap();
        for k in 0..3u32 {
            let h = FrameHeader {
                msg: MsgHeader {
                    seq: u64::from(k),
                    t_event_ns: 1_000_000_000 + u64::from(k) * 40_000_000,
                    t_publish_ns: 1_000_000_000 + u64::from(k) * 40_000_000 + 3_000_000,
                },
                width: 4,
                height: 2,
                pixel_format: PIXEL_FORMAT_MONO8,
                exposure_us: 800.0 + k as f32,
                gain_db: 1.5,
                camera_frame_id: 10 + k,
                offset_x_px: 100 + k,
                offset_y_px: 200,
            };
            let mut data = h.to_wire();
            data.extend(std::iter::repeat_n(k as u8, 8));
            let t = h.msg.t_publish_ns;
            r.write(frames, t, t, data).unwrap();
            r.write(other, t + 1, t + 1, vec![0; 4]).unwrap();
        }
        r.finish().unwrap();
        let fast = FileOptions {
            as_fast_as_possible: true,
            ..FileOptions::default()
        };
        let mut cam = RecordedFrames::open(&path, &fast, Arc::new(ManualClock::new(0))).unwrap();
        let a = cam.configure(&Settings::default()).unwrap();
        assert_eq!((a.roi.x, a.roi.width, a.exposure_us), (100, 4, 800.0));
        let mut got = Vec::new();
        while let Grab::Frame(m, p) = cam.next(Duration::ZERO, &mut NoLoans).unwrap() {
            got.push((
                m.device_ns,
                m.roi.x,
                m.roi.y,
                m.frame_id,
                m.exposure_us,
                p.bytes().to_vec(),
            ));
            assert!(m.mid_exposure);
        }
        assert_eq!(got.len(), 3);
        assert_eq!(
            got[2],
            (Some(1_080_000_000), 102, 200, 12, 802.0, vec![2; 8])
        );
    }

    #[test]
    fn a_recording_without_frames_or_with_bad_ones_is_refused() {
        let (_path_dir, path) = recording("none");
        let mut r = Recorder::create(&path, RecorderOptions::default()).unwrap();
        let other = r
            .add_channel(&bus_channel("platform/state").unwrap())
            .unwrap();
        r.write(other, 1, 1, vec![0; 4]).unwrap();
        r.finish().unwrap();
        let e = RecordedFrames::open(
            &path,
            &FileOptions::default(),
            Arc::new(ManualClock::new(0)),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(e.contains("no camera/frame"), "{e}");

        let (_bad_dir, bad) = recording("bad");
        let mut r = Recorder::create(&bad, RecorderOptions::default()).unwrap();
        let frames = r
            .add_channel(&bus_channel("camera/frame").unwrap())
            .unwrap();
        let h = FrameHeader {
            width: 1000,
            height: 1000,
            pixel_format: PIXEL_FORMAT_MONO8,
            ..FrameHeader::default()
        };
        let mut data = h.to_wire();
        data.extend([0u8; 10]);
        r.write(frames, 1, 1, data).unwrap();
        r.write(frames, 2, 2, vec![1, 2, 3]).unwrap();
        r.finish().unwrap();
        let e = RecordedFrames::open(&bad, &FileOptions::default(), Arc::new(ManualClock::new(0)))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("1000x1000"), "{e}");
        assert!(std::fs::remove_file(&bad).is_ok());
        assert!(
            RecordedFrames::open(&bad, &FileOptions::default(), Arc::new(ManualClock::new(0)))
                .is_err()
        );
    }
}

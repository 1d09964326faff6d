//! The black box: an always-on recording of every topic — raw device traffic included, camera
//! frames decimated — into a size-capped ring of MCAP files, so that an incident can be
//! replayed afterwards (`agvloc run --config F --replay SEGMENT.mcap`, docs/deployment.md).
//!
//! Each segment is an ordinary `agvloc record` file, crash-safe in the same way: chunks are
//! written whole and flushed (`fsync`) at least once a second, so a power cut loses at most
//! the last second and leaves a file its readers accept (docs/recording.md). A segment is
//! closed after `segment_s` or `segment_mib`; the oldest segments are deleted while the ring is
//! above `max_total_mib`.

use crate::{Counters, Node, Step};
use agvloc_bus::dynamic::{self, AnySubscriber};
use agvloc_bus::topic::{all_topics, base_topic, CameraFrameTopic, SliceTopic};
use agvloc_bus::{ipc, Bus};
use agvloc_record::{bus_channel, ChannelId, Compression, Recorder, RecorderOptions};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Settings of the black box (`[blackbox]` of agvloc.toml).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct BlackBoxSettings {
    /// The ring's folder (created if missing).
    pub dir: PathBuf,
    /// The ring's size: the oldest segments go beyond it, MiB.
    pub max_total_mib: u64,
    /// A segment is closed at this size (message bytes, before compression), MiB.
    pub segment_mib: u64,
    /// … or at this age, s.
    pub segment_s: f64,
    /// One camera frame in this many is kept (1 every frame, 0 none).
    pub frame_every: u32,
}

impl Default for BlackBoxSettings {
    /// `/var/lib/agvloc/blackbox`, 4 GiB in segments of 256 MiB or 5 minutes, one frame in 25.
    fn default() -> Self {
        Self {
            dir: PathBuf::from("/var/lib/agvloc/blackbox"),
            max_total_mib: 4096,
            segment_mib: 256,
            segment_s: 300.0,
            frame_every: 25,
        }
    }
}

impl BlackBoxSettings {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=1 << 24).contains(&self.max_total_mib) {
            return Err(format!(
                "max_total_mib = {}: 1 to 16777216",
                self.max_total_mib
            ));
        }
        if !(1..=self.max_total_mib).contains(&self.segment_mib) {
            return Err(format!(
                "segment_mib = {}: 1 to max_total_mib",
                self.segment_mib
            ));
        }
        if !(self.segment_s.is_finite() && (1.0..=86_400.0).contains(&self.segment_s)) {
            return Err(format!("segment_s = {}: 1 to 86400 s", self.segment_s));
        }
        Ok(())
    }
}

/// Whether `dir` (or, when it does not exist yet, the folder it would be made in) can be
/// written by this process.
pub fn writable(dir: &Path) -> bool {
    let mut at = dir;
    while !at.exists() {
        match at.parent() {
            Some(p) if !p.as_os_str().is_empty() => at = p,
            _ => at = Path::new("."),
        }
    }
    let Ok(c) = std::ffi::CString::new(at.as_os_str().as_encoded_bytes()) else {
        return false;
    };
    // SAFETY: access(2) with a NUL-terminated path.
    unsafe { libc::access(c.as_ptr(), libc::W_OK) == 0 }
}

/// The segments of a ring folder, oldest first, with their sizes in bytes.
pub fn segments(dir: &Path) -> std::io::Result<Vec<(PathBuf, u64)>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("blackbox-") && name.ends_with(".mcap") {
            v.push((e.path(), e.metadata()?.len()));
        }
    }
    // The names carry the start time, zero-padded: their order is the time order.
    v.sort();
    Ok(v)
}

/// The black box node.
pub struct BlackBoxNode {
    settings: BlackBoxSettings,
    taps: Vec<(Box<dyn AnySubscriber>, &'static str)>,
    recorder: Option<(Recorder, Vec<ChannelId>, PathBuf, u64)>,
    ring: VecDeque<(PathBuf, u64)>,
    segment_bytes: u64,
    /// Frames seen per camera chain (front, back): each camera's are thinned on its own.
    frames_seen: [u64; 2],
    messages: u64,
    errors: u64,
    segments_written: u64,
    deleted: u64,
    last_cleanup_ns: u64,
}

impl BlackBoxNode {
    /// The black box on `bus`, writing into `settings.dir`.
    pub fn new(bus: &Bus<ipc::Service>, settings: BlackBoxSettings) -> anyhow::Result<Self> {
        settings.validate().map_err(anyhow::Error::msg)?;
        std::fs::create_dir_all(&settings.dir).map_err(|e| {
            anyhow::anyhow!("black box: cannot create {}: {e}", settings.dir.display())
        })?;
        let mut taps = Vec::new();
        for topic in all_topics() {
            if base_topic(topic) == CameraFrameTopic::NAME && settings.frame_every == 0 {
                continue;
            }
            taps.push((dynamic::subscriber(bus, topic)?, topic));
        }
        let ring = segments(&settings.dir)?.into();
        Ok(Self {
            settings,
            taps,
            recorder: None,
            ring,
            segment_bytes: 0,
            frames_seen: [0; 2],
            messages: 0,
            errors: 0,
            segments_written: 0,
            deleted: 0,
            last_cleanup_ns: 0,
        })
    }

    /// The segments on disk now, oldest first (the one being written last).
    pub fn ring(&self) -> Vec<PathBuf> {
        self.ring.iter().map(|(p, _)| p.clone()).collect()
    }

    fn open_segment(&mut self, now_ns: u64) -> anyhow::Result<()> {
        // Named by the wall clock (UTC, ns since 1970), so that the names sort in time order
        // across reboots and say when; a clock set back never overwrites (the host ns too).
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let path = self
            .settings
            .dir
            .join(format!("blackbox-{wall:020}-{now_ns:020}.mcap"));
        let mut rec = Recorder::create(
            &path,
            RecorderOptions {
                compression: Compression::Zstd,
                ..RecorderOptions::default()
            },
        )?;
        let mut channels = Vec::new();
        for (_, topic) in &self.taps {
            channels.push(rec.add_channel(&bus_channel(topic)?)?);
        }
        self.ring.push_back((path.clone(), 0));
        self.recorder = Some((rec, channels, path, now_ns));
        self.segment_bytes = 0;
        self.trim()?;
        Ok(())
    }

    fn close_segment(&mut self) -> anyhow::Result<()> {
        if let Some((rec, _, path, _)) = self.recorder.take() {
            rec.finish()?;
            let size = std::fs::metadata(&path).map_or(0, |m| m.len());
            if let Some(last) = self.ring.back_mut() {
                last.1 = size;
            }
            self.segments_written += 1;
        }
        Ok(())
    }

    /// Deletes the oldest closed segments while the ring is over its size.
    fn trim(&mut self) -> anyhow::Result<()> {
        let sizes: Vec<u64> = self.ring.iter().map(|s| s.1).collect();
        let n = to_delete(
            &sizes,
            self.settings.max_total_mib << 20,
            self.settings.segment_mib << 20,
        );
        for _ in 0..n {
            if let Some((old, _)) = self.ring.pop_front() {
                match std::fs::remove_file(&old) {
                    Ok(()) => self.deleted += 1,
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => {
                        self.errors += 1;
                        tracing::warn!("black box: cannot delete {}: {e}", old.display());
                    }
                }
            }
        }
        Ok(())
    }
}

/// How many of the oldest segments (sizes oldest first; the last is the one being written) go
/// so that the closed ones plus the open one at its allowed size `open` fit in `cap`. The open
/// segment is never deleted.
pub fn to_delete(sizes: &[u64], cap: u64, open: u64) -> usize {
    let Some((_, closed)) = sizes.split_last() else {
        return 0;
    };
    let mut total: u64 = closed.iter().sum::<u64>() + open;
    let mut n = 0;
    while n < closed.len() && total > cap {
        total -= closed[n];
        n += 1;
    }
    n
}

impl Node for BlackBoxNode {
    fn name(&self) -> &'static str {
        "blackbox"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        let due = self.recorder.as_ref().is_none_or(|(_, _, _, start)| {
            now_ns.saturating_sub(*start) as f64 * 1e-9 >= self.settings.segment_s
        }) || self.segment_bytes >= self.settings.segment_mib << 20;
        if due {
            self.close_segment()?;
            self.open_segment(now_ns)?;
        }
        let Some((rec, channels, _, _)) = self.recorder.as_mut() else {
            return Ok(Step::Idle);
        };
        let mut got = false;
        for (k, (sub, topic)) in self.taps.iter_mut().enumerate() {
            while let Some(m) = sub.receive()? {
                got = true;
                if base_topic(topic) == CameraFrameTopic::NAME {
                    let seen = &mut self.frames_seen[usize::from(*topic != CameraFrameTopic::NAME)];
                    *seen += 1;
                    if !(*seen - 1).is_multiple_of(u64::from(self.settings.frame_every.max(1))) {
                        continue;
                    }
                }
                self.segment_bytes += m.bytes.len() as u64;
                rec.write(
                    channels[k],
                    m.header.t_publish_ns,
                    m.header.t_publish_ns,
                    m.bytes,
                )?;
                self.messages += 1;
            }
        }
        // Quiet topics are on disk within the flush interval too (crash safety).
        rec.tick(now_ns)?;
        if now_ns.saturating_sub(self.last_cleanup_ns) > 1_000_000_000 {
            self.last_cleanup_ns = now_ns;
            let size = self.segment_bytes;
            if let Some(last) = self.ring.back_mut() {
                last.1 = size;
            }
        }
        if got {
            return Ok(Step::Busy);
        }
        std::thread::sleep(Duration::from_millis(2));
        Ok(Step::Idle)
    }

    fn counters(&self) -> Counters {
        Counters {
            connected: self.recorder.is_some(),
            messages_in: self.messages,
            messages_out: self.segments_written,
            errors: self.errors,
            last_error_code: 0,
        }
    }

    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        self.close_segment()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_drops_its_oldest_segments_to_stay_under_its_size() {
        const M: u64 = 1 << 20;
        // 4 MiB ring, 1 MiB segments: three closed of 1 MiB and the open one fit.
        assert_eq!(to_delete(&[M, M, M, 0], 4 * M, M), 0);
        assert_eq!(to_delete(&[M, M, M, M, 0], 4 * M, M), 1);
        assert_eq!(to_delete(&[3 * M, M, M, 0], 4 * M, M), 1);
        // Never the one being written, even when it alone is too big.
        assert_eq!(to_delete(&[0], M, 8 * M), 0);
        assert_eq!(to_delete(&[M, 0], M, 8 * M), 1);
        assert_eq!(to_delete(&[], M, M), 0);
    }

    #[test]
    fn absurd_settings_are_refused() {
        for s in [
            BlackBoxSettings {
                max_total_mib: 0,
                ..Default::default()
            },
            BlackBoxSettings {
                segment_mib: 10_000,
                max_total_mib: 100,
                ..Default::default()
            },
            BlackBoxSettings {
                segment_s: f64::INFINITY,
                ..Default::default()
            },
        ] {
            assert!(s.validate().is_err(), "{s:?}");
        }
        assert!(BlackBoxSettings::default().validate().is_ok());
    }
}

//! The byte links of agvloc's serial drivers (platform, IMU).
//!
//! [`Link`] is what a driver needs of a port: read with a timeout, write. [`SerialLink`] is a
//! real port (`serialport`) that survives the device disappearing: a read error closes it, and
//! later reads reopen it by path (a udev symlink keeps the path across replugs), counting every
//! disconnect and reconnect. [`MemoryLink::pair`] joins a driver to an in-process simulated
//! device for unit tests.
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Errors of a link.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The port could not be opened.
    #[error("{path}: cannot open: {reason}")]
    Open {
        /// The port.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The device is gone (unplugged, or its far end closed); the link will try to reopen.
    #[error("{path}: disconnected: {reason}")]
    Disconnected {
        /// The port.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// Counters of a link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Bytes read.
    pub bytes_in: u64,
    /// Bytes written.
    pub bytes_out: u64,
    /// Times the device went away.
    pub disconnects: u64,
    /// Times the port was opened again after a disconnect.
    pub reconnects: u64,
}

/// A byte link to a device.
pub trait Link {
    /// Reads what has arrived, waiting up to `timeout` for the first byte; `Ok(0)` when
    /// nothing came in time (or the device is away and could not be reopened yet).
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, LinkError>;
    /// Writes all of `bytes`.
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError>;
    /// Throws away what has arrived and not been read.
    fn discard_input(&mut self);
    /// Whether the device is there now.
    fn connected(&self) -> bool;
    /// The link's counters.
    fn stats(&self) -> LinkStats;
    /// What the link is (a path), for messages.
    fn describe(&self) -> String;
}

impl<L: Link + ?Sized> Link for Box<L> {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, LinkError> {
        (**self).read(buf, timeout)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        (**self).write_all(bytes)
    }
    fn discard_input(&mut self) {
        (**self).discard_input()
    }
    fn connected(&self) -> bool {
        (**self).connected()
    }
    fn stats(&self) -> LinkStats {
        (**self).stats()
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
}

/// Which way bytes went on a [`Tapped`] link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// From the device.
    Received,
    /// To the device.
    Sent,
}

/// A link that reports every chunk read from or written to it (for recording raw traffic).
pub struct Tapped<L: Link, F: FnMut(Direction, &[u8])> {
    inner: L,
    tap: F,
}

impl<L: Link, F: FnMut(Direction, &[u8])> Tapped<L, F> {
    /// Wraps `inner`; `tap` sees every chunk.
    pub fn new(inner: L, tap: F) -> Self {
        Self { inner, tap }
    }
}

impl<L: Link, F: FnMut(Direction, &[u8])> Link for Tapped<L, F> {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, LinkError> {
        let n = self.inner.read(buf, timeout)?;
        if n > 0 {
            (self.tap)(Direction::Received, &buf[..n]);
        }
        Ok(n)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.inner.write_all(bytes)?;
        (self.tap)(Direction::Sent, bytes);
        Ok(())
    }
    fn discard_input(&mut self) {
        self.inner.discard_input()
    }
    fn connected(&self) -> bool {
        self.inner.connected()
    }
    fn stats(&self) -> LinkStats {
        self.inner.stats()
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// Serial settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialConfig {
    /// Port path (`/dev/ttyUSB0`, or better a udev symlink such as `/dev/agvloc-imu`).
    pub path: PathBuf,
    /// Baud rate (8N1 always).
    pub baud: u32,
    /// Wait this long between attempts to reopen a port that went away.
    pub reopen_interval: Duration,
}

impl SerialConfig {
    /// `path` at `baud`, retrying every 200 ms.
    pub fn new(path: impl AsRef<Path>, baud: u32) -> Self {
        Self {
            path: path.as_ref().to_path_buf(),
            baud,
            reopen_interval: Duration::from_millis(200),
        }
    }
}

/// A real serial port that reopens itself after the device disappears.
pub struct SerialLink {
    config: SerialConfig,
    port: Option<Box<dyn serialport::SerialPort>>,
    next_attempt: Instant,
    stats: LinkStats,
}

impl std::fmt::Debug for SerialLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SerialLink")
            .field("config", &self.config)
            .field("connected", &self.port.is_some())
            .field("stats", &self.stats)
            .finish()
    }
}

fn open_port(config: &SerialConfig) -> Result<Box<dyn serialport::SerialPort>, LinkError> {
    serialport::new(config.path.to_string_lossy(), config.baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .timeout(Duration::from_millis(10))
        .open()
        .map_err(|e| LinkError::Open {
            path: config.path.clone(),
            reason: e.to_string(),
        })
}

impl SerialLink {
    /// Opens the port; fails if it cannot be opened now (a driver starting without its
    /// device says so at once).
    pub fn open(config: SerialConfig) -> Result<Self, LinkError> {
        let port = open_port(&config)?;
        Ok(Self {
            next_attempt: Instant::now(),
            config,
            port: Some(port),
            stats: LinkStats::default(),
        })
    }

    fn lose(&mut self, reason: String) -> LinkError {
        if self.port.take().is_some() {
            self.stats.disconnects += 1;
            tracing::warn!(port = %self.config.path.display(), %reason, "serial device disconnected");
        }
        self.next_attempt = Instant::now() + self.config.reopen_interval;
        LinkError::Disconnected {
            path: self.config.path.clone(),
            reason,
        }
    }

    fn ensure_open(&mut self) -> bool {
        if self.port.is_some() {
            return true;
        }
        if Instant::now() < self.next_attempt {
            return false;
        }
        match open_port(&self.config) {
            Ok(p) => {
                self.port = Some(p);
                self.stats.reconnects += 1;
                tracing::info!(port = %self.config.path.display(), "serial device reconnected");
                true
            }
            Err(_) => {
                self.next_attempt = Instant::now() + self.config.reopen_interval;
                false
            }
        }
    }
}

impl Link for SerialLink {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, LinkError> {
        if !self.ensure_open() {
            std::thread::sleep(timeout.min(self.config.reopen_interval));
            return Ok(0);
        }
        let Some(port) = self.port.as_mut() else {
            return Ok(0);
        };
        if let Err(e) = port.set_timeout(timeout.max(Duration::from_millis(1))) {
            return Err(self.lose(e.to_string()));
        }
        match port.read(buf) {
            Ok(0) => Err(self.lose("end of file".to_owned())),
            Ok(n) => {
                self.stats.bytes_in += n as u64;
                Ok(n)
            }
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(0),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(self.lose(e.to_string())),
        }
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        if !self.ensure_open() {
            return Err(LinkError::Disconnected {
                path: self.config.path.clone(),
                reason: "not reconnected yet".to_owned(),
            });
        }
        let Some(port) = self.port.as_mut() else {
            return Ok(());
        };
        match port.write_all(bytes).and_then(|()| port.flush()) {
            Ok(()) => {
                self.stats.bytes_out += bytes.len() as u64;
                Ok(())
            }
            Err(e) => Err(self.lose(e.to_string())),
        }
    }

    fn discard_input(&mut self) {
        if let Some(p) = self.port.as_mut() {
            let _ = p.clear(serialport::ClearBuffer::Input);
        }
    }

    fn connected(&self) -> bool {
        self.port.is_some()
    }

    fn stats(&self) -> LinkStats {
        self.stats
    }

    fn describe(&self) -> String {
        self.config.path.display().to_string()
    }
}

#[derive(Debug, Default)]
struct Pipe {
    bytes: VecDeque<u8>,
    closed: bool,
}

#[derive(Debug, Default)]
struct Shared {
    pipe: Mutex<Pipe>,
    ready: Condvar,
}

/// One end of an in-process byte link (for unit tests and in-process simulation).
#[derive(Debug)]
pub struct MemoryLink {
    rx: Arc<Shared>,
    tx: Arc<Shared>,
    stats: LinkStats,
    name: &'static str,
}

impl MemoryLink {
    /// Two joined ends: what one writes the other reads.
    pub fn pair() -> (Self, Self) {
        let a = Arc::new(Shared::default());
        let b = Arc::new(Shared::default());
        (
            Self {
                rx: a.clone(),
                tx: b.clone(),
                stats: LinkStats::default(),
                name: "memory-a",
            },
            Self {
                rx: b,
                tx: a,
                stats: LinkStats::default(),
                name: "memory-b",
            },
        )
    }

    /// Closes this end: the other end's reads fail as a disconnected device's.
    pub fn close(&self) {
        if let Ok(mut p) = self.tx.pipe.lock() {
            p.closed = true;
        }
        self.tx.ready.notify_all();
    }
}

impl Drop for MemoryLink {
    fn drop(&mut self) {
        self.close();
    }
}

impl Link for MemoryLink {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, LinkError> {
        let disconnected = || LinkError::Disconnected {
            path: PathBuf::from("memory"),
            reason: "the other end closed".to_owned(),
        };
        let Ok(guard) = self.rx.pipe.lock() else {
            return Err(disconnected());
        };
        let Ok((mut pipe, _)) = self
            .rx
            .ready
            .wait_timeout_while(guard, timeout, |p| p.bytes.is_empty() && !p.closed)
        else {
            return Err(disconnected());
        };
        if pipe.bytes.is_empty() && pipe.closed {
            return Err(disconnected());
        }
        let n = buf.len().min(pipe.bytes.len());
        for (dst, src) in buf.iter_mut().zip(pipe.bytes.drain(..n)) {
            *dst = src;
        }
        self.stats.bytes_in += n as u64;
        Ok(n)
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        let Ok(mut pipe) = self.tx.pipe.lock() else {
            return Err(LinkError::Disconnected {
                path: PathBuf::from("memory"),
                reason: "poisoned".to_owned(),
            });
        };
        pipe.bytes.extend(bytes);
        self.stats.bytes_out += bytes.len() as u64;
        drop(pipe);
        self.tx.ready.notify_all();
        Ok(())
    }

    fn discard_input(&mut self) {
        if let Ok(mut p) = self.rx.pipe.lock() {
            p.bytes.clear();
        }
    }

    fn connected(&self) -> bool {
        self.rx.pipe.lock().map(|p| !p.closed).unwrap_or(false)
    }

    fn stats(&self) -> LinkStats {
        self.stats
    }

    fn describe(&self) -> String {
        self.name.to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_pair_carries_bytes_both_ways_and_reports_closing() {
        let (mut a, mut b) = MemoryLink::pair();
        a.write_all(&[1, 2, 3]).unwrap();
        let mut buf = [0u8; 8];
        assert_eq!(b.read(&mut buf, Duration::from_secs(5)).unwrap(), 3);
        assert_eq!(&buf[..3], &[1, 2, 3]);
        assert_eq!(b.read(&mut buf, Duration::from_millis(1)).unwrap(), 0);
        b.write_all(&[9]).unwrap();
        assert_eq!(a.read(&mut buf, Duration::from_secs(5)).unwrap(), 1);
        drop(a);
        assert!(matches!(
            b.read(&mut buf, Duration::from_secs(5)),
            Err(LinkError::Disconnected { .. })
        ));
    }

    #[test]
    fn a_tapped_link_reports_both_directions() {
        let (a, mut b) = MemoryLink::pair();
        let mut seen = Vec::new();
        {
            let mut t = Tapped::new(a, |d, bytes: &[u8]| seen.push((d, bytes.to_vec())));
            t.write_all(&[1, 2]).unwrap();
            b.write_all(&[3]).unwrap();
            let mut buf = [0u8; 4];
            assert_eq!(t.read(&mut buf, Duration::from_secs(5)).unwrap(), 1);
        }
        assert_eq!(
            seen,
            vec![
                (Direction::Sent, vec![1, 2]),
                (Direction::Received, vec![3])
            ]
        );
    }

    #[test]
    fn opening_a_missing_port_names_it() {
        let e = SerialLink::open(SerialConfig::new("/dev/agvloc-no-such-port", 9600)).unwrap_err();
        assert!(e.to_string().contains("/dev/agvloc-no-such-port"), "{e}");
    }
}

//! Pseudo-terminals: a simulated serial device holds the master side, the driver opens the
//! slave (`/dev/pts/N`) as it would open `/dev/ttyUSB0`.
//!
//! [`ReplugPort`] adds what udev gives a real device: a stable symlink. Unplugging closes the
//! master (the driver's reads fail as on a vanished USB adapter); replugging makes a new
//! pseudo-terminal and points the symlink at it, as udev does for the re-enumerated device.

use rustix::event::{poll, PollFd, PollFlags, Timespec};
use rustix::fd::{AsFd, OwnedFd};
use rustix::pty::{grantpt, openpt, ptsname, unlockpt, OpenptFlags};
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Errors of pseudo-terminal handling.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    /// The system refused a pseudo-terminal operation.
    #[error("pseudo-terminal: {what}")]
    Os {
        /// What was being done.
        what: &'static str,
        /// The error.
        source: std::io::Error,
    },
}

fn os(what: &'static str) -> impl FnOnce(rustix::io::Errno) -> PtyError {
    move |e| PtyError::Os {
        what,
        source: e.into(),
    }
}

/// The master side of a pseudo-terminal: what a simulated device reads and writes.
#[derive(Debug)]
pub struct Pty {
    master: File,
    path: PathBuf,
}

impl Pty {
    /// A new pseudo-terminal in raw mode (no echo, no line discipline), like a serial port.
    pub fn open() -> Result<Self, PtyError> {
        let fd: OwnedFd = openpt(OpenptFlags::RDWR | OpenptFlags::NOCTTY).map_err(os("openpt"))?;
        grantpt(&fd).map_err(os("grantpt"))?;
        unlockpt(&fd).map_err(os("unlockpt"))?;
        let name = ptsname(&fd, Vec::new()).map_err(os("ptsname"))?;
        let path = PathBuf::from(name.to_string_lossy().into_owned());
        // Raw mode on the slave's line discipline, so bytes pass unchanged both ways.
        let slave = File::options()
            .read(true)
            .write(true)
            .open(&path)
            .map_err(|source| PtyError::Os {
                what: "open slave",
                source,
            })?;
        let mut t = rustix::termios::tcgetattr(&slave).map_err(os("tcgetattr"))?;
        t.make_raw();
        rustix::termios::tcsetattr(&slave, rustix::termios::OptionalActions::Now, &t)
            .map_err(os("tcsetattr"))?;
        drop(slave);
        // Non-blocking: with no driver reading, the line discipline's buffer fills, and a
        // blocking write would hang the device for good (a real device's bytes are simply
        // lost when nobody listens).
        let flags = rustix::fs::fcntl_getfl(&fd).map_err(os("fcntl"))?;
        rustix::fs::fcntl_setfl(&fd, flags | rustix::fs::OFlags::NONBLOCK).map_err(os("fcntl"))?;
        Ok(Self {
            master: File::from(fd),
            path,
        })
    }

    /// The slave's path, for the driver to open.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads what the driver wrote, waiting up to `timeout`; `Ok(0)` if nothing came. An
    /// error means the driver side is gone for good (it never is while the slave is closed
    /// and reopened).
    pub fn read(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        let ts = Timespec {
            tv_sec: timeout.as_secs() as i64,
            tv_nsec: i64::from(timeout.subsec_nanos()),
        };
        let fd = self.master.as_fd();
        let mut fds = [PollFd::new(&fd, PollFlags::IN)];
        let ready = poll(&mut fds, Some(&ts)).map_err(std::io::Error::from)?;
        if ready == 0 {
            return Ok(0);
        }
        if fds[0].revents().contains(PollFlags::HUP) && !fds[0].revents().contains(PollFlags::IN) {
            // No slave has the port open right now: nothing to read.
            std::thread::sleep(timeout.min(Duration::from_millis(5)));
            return Ok(0);
        }
        match self.master.read(buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(0),
            // EIO while the slave is closed: the driver is between open and reopen.
            Err(e) if e.raw_os_error() == Some(5) => Ok(0),
            Err(e) => Err(e),
        }
    }

    /// Writes bytes to the driver.
    pub fn write_all(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        let mut rest = bytes;
        let mut waited = 0;
        while !rest.is_empty() {
            match self.master.write(rest) {
                Ok(0) => return Ok(()),
                Ok(n) => rest = &rest[n..],
                // Full: the driver is slow for a moment (wait a little), or nobody reads (what
                // is left is lost, as on a wire nobody listens to).
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if waited >= 20 {
                        return Ok(());
                    }
                    waited += 1;
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}

/// A simulated device's port with a stable name that survives unplug and replug.
#[derive(Debug)]
pub struct ReplugPort {
    link: PathBuf,
    pty: Option<Pty>,
}

impl ReplugPort {
    /// A pseudo-terminal reachable as the symlink `link` (which is replaced if it exists).
    pub fn new(link: impl AsRef<Path>) -> Result<Self, PtyError> {
        let mut p = Self {
            link: link.as_ref().to_path_buf(),
            pty: None,
        };
        p.replug()?;
        Ok(p)
    }

    /// The stable path the driver opens.
    pub fn path(&self) -> &Path {
        &self.link
    }

    /// The pseudo-terminal, while plugged in.
    pub fn pty(&mut self) -> Option<&mut Pty> {
        self.pty.as_mut()
    }

    /// Pulls the plug: the pseudo-terminal closes and the symlink dangles.
    pub fn unplug(&mut self) {
        self.pty = None;
        let _ = std::fs::remove_file(&self.link);
    }

    /// Plugs in again: a new pseudo-terminal behind the same symlink.
    pub fn replug(&mut self) -> Result<(), PtyError> {
        let pty = Pty::open()?;
        let tmp = self.link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(pty.path(), &tmp).map_err(|source| PtyError::Os {
            what: "symlink",
            source,
        })?;
        std::fs::rename(&tmp, &self.link).map_err(|source| PtyError::Os {
            what: "rename symlink",
            source,
        })?;
        self.pty = Some(pty);
        Ok(())
    }
}

impl Drop for ReplugPort {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.link);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_serial::{Link, SerialConfig, SerialLink};

    #[test]
    fn a_serial_driver_talks_to_a_pseudo_terminal_and_survives_a_replug() {
        let dir = crate::scratch::scratch_dir("pty");
        let mut port = ReplugPort::new(dir.join("ttyTEST")).unwrap();
        let mut cfg = SerialConfig::new(port.path(), 115_200);
        cfg.reopen_interval = Duration::from_millis(1);
        let mut link = SerialLink::open(cfg).unwrap();

        let bytes: Vec<u8> = (0..=255).collect(); // every byte value passes unchanged
        port.pty().unwrap().write_all(&bytes).unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 512];
        while got.len() < bytes.len() {
            let n = link.read(&mut buf, Duration::from_secs(5)).unwrap();
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, bytes);
        link.write_all(&[0xFA, 0xFF, 0x30, 0x00, 0xD1]).unwrap();
        let mut back = [0u8; 16];
        let mut n = 0;
        while n < 5 {
            n += port
                .pty()
                .unwrap()
                .read(&mut back[n..], Duration::from_secs(5))
                .unwrap();
        }
        assert_eq!(&back[..5], &[0xFA, 0xFF, 0x30, 0x00, 0xD1]);

        port.unplug();
        let mut saw_disconnect = false;
        for _ in 0..1000 {
            if link.read(&mut buf, Duration::from_millis(5)).is_err() {
                saw_disconnect = true;
                break;
            }
        }
        assert!(saw_disconnect, "reads fail once the device is gone");
        port.replug().unwrap();
        port.pty().unwrap().write_all(b"again").unwrap();
        let mut got = Vec::new();
        for _ in 0..2000 {
            if let Ok(n) = link.read(&mut buf, Duration::from_millis(5)) {
                got.extend_from_slice(&buf[..n]);
            }
            if got.len() >= 5 {
                break;
            }
        }
        assert_eq!(got, b"again");
        assert_eq!(link.stats().disconnects, 1);
        assert_eq!(link.stats().reconnects, 1);
    }
}

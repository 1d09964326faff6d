//! A simulated serial device in its own thread, on a pseudo-terminal that can be unplugged and
//! replugged behind a stable path.

use crate::pty::{PtyError, ReplugPort};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A device's behaviour: bytes in, bytes out.
pub trait SerialDevice: Send + 'static {
    /// The driver wrote `bytes`; append the device's answer to `out`.
    fn on_bytes(&mut self, bytes: &[u8], now: Instant, out: &mut Vec<u8>);
    /// Called every few milliseconds: a streaming device appends what is due to `out`.
    fn tick(&mut self, _now: Instant, _out: &mut Vec<u8>) {}
}

enum Control {
    Unplug,
    Replug,
    Inject(Vec<u8>),
    Stop,
}

/// A running simulated device. Dropping it stops the device.
pub struct DeviceThread<D: SerialDevice> {
    path: PathBuf,
    device: Arc<Mutex<D>>,
    control: Sender<Control>,
    thread: Option<JoinHandle<()>>,
}

impl<D: SerialDevice> DeviceThread<D> {
    /// Starts `device` on a pseudo-terminal reachable as `link` (a symlink).
    pub fn spawn(device: D, link: impl AsRef<Path>) -> Result<Self, PtyError> {
        let mut port = ReplugPort::new(link)?;
        let path = port.path().to_path_buf();
        let device = Arc::new(Mutex::new(device));
        let (control, rx): (Sender<Control>, Receiver<Control>) = channel();
        let dev = device.clone();
        let thread = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            let mut out = Vec::new();
            let mut plugged = true;
            loop {
                match rx.try_recv() {
                    Ok(Control::Stop) | Err(std::sync::mpsc::TryRecvError::Disconnected) => break,
                    Ok(Control::Unplug) => {
                        port.unplug();
                        plugged = false;
                    }
                    Ok(Control::Replug) => {
                        plugged = port.replug().is_ok();
                    }
                    Ok(Control::Inject(bytes)) => {
                        if let Some(pty) = port.pty().filter(|_| plugged) {
                            let _ = pty.write_all(&bytes);
                        }
                    }
                    Err(std::sync::mpsc::TryRecvError::Empty) => {}
                }
                let Some(pty) = port.pty().filter(|_| plugged) else {
                    // Unplugged, the device runs on and what it sends is lost.
                    if let Ok(mut d) = dev.lock() {
                        out.clear();
                        d.tick(Instant::now(), &mut out);
                    }
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                };
                let n = pty.read(&mut buf, Duration::from_millis(2)).unwrap_or(0);
                out.clear();
                if let Ok(mut d) = dev.lock() {
                    let now = Instant::now();
                    if n > 0 {
                        d.on_bytes(&buf[..n], now, &mut out);
                    }
                    d.tick(now, &mut out);
                }
                if !out.is_empty() {
                    // A driver that is not reading makes the write fail or block briefly; a
                    // device just carries on.
                    let _ = pty.write_all(&out);
                }
            }
        });
        Ok(Self {
            path,
            device,
            control,
            thread: Some(thread),
        })
    }

    /// The stable path the driver opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Runs `f` on the device's state (to inspect or change it).
    pub fn with<R>(&self, f: impl FnOnce(&mut D) -> R) -> Option<R> {
        self.device.lock().ok().map(|mut d| f(&mut d))
    }

    /// The device's state, shared (for a simulation that reads it from another thread).
    pub fn shared(&self) -> Arc<Mutex<D>> {
        self.device.clone()
    }

    /// Writes `bytes` onto the line as if the device had sent them (noise on the wire); lost
    /// while unplugged.
    pub fn inject(&self, bytes: Vec<u8>) {
        let _ = self.control.send(Control::Inject(bytes));
    }

    /// Pulls the plug.
    pub fn unplug(&self) {
        let _ = self.control.send(Control::Unplug);
    }

    /// Plugs it in again (a new pseudo-terminal behind the same path).
    pub fn replug(&self) {
        let _ = self.control.send(Control::Replug);
    }
}

impl<D: SerialDevice> Drop for DeviceThread<D> {
    fn drop(&mut self) {
        let _ = self.control.send(Control::Stop);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

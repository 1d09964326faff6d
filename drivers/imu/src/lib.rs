//! The IMU (docs/design.md §1, docs/protocols.md §2): an Xsens device on XBus. [`XbusImu`] configures it
//! (GoToConfig → ReqDID → SetOutputConfiguration → GoToMeasurement, each with retries), or
//! listens passively to a device already measuring, and turns MTData2 into
//! [`ImuSample`](agvloc_bus::payload::ImuSample)s stamped on the host clock.
#![forbid(unsafe_code)]

use agvloc_bus::clock::{DeviceClockConfig, DeviceClockMapper, DeviceStamp};
use agvloc_bus::payload::ImuSample;
use agvloc_protocols::xbus::{self, data_id, mid, CoordinateFrame, FrameDecoder, MtData2};
use agvloc_serial::{Link, LinkError};
use std::time::{Duration, Instant};

/// Errors of the IMU driver.
#[derive(Debug, thiserror::Error)]
pub enum ImuError {
    /// A configuration step got no acknowledge after every retry.
    #[error("{port}: no reply to {step} after {tries} tries")]
    NoReply {
        /// The port.
        port: String,
        /// The step.
        step: &'static str,
        /// Tries made.
        tries: u32,
    },
    /// The device answered with an XBus error.
    #[error("{port}: the device refused {step} with error code {code:#04x}")]
    Refused {
        /// The port.
        port: String,
        /// The step.
        step: &'static str,
        /// The XBus error code.
        code: u8,
    },
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
}

/// Counters of the IMU driver.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ImuStats {
    /// Samples delivered.
    pub samples: u64,
    /// Frames whose checksum failed.
    pub checksum: u64,
    /// Times the decoder had to skip bytes to find a frame (garbage, false preambles).
    pub resync: u64,
    /// Packets missing by the packet counter.
    pub gaps: u64,
    /// Packets repeated by the packet counter (dropped).
    pub duplicates: u64,
    /// MTData2 messages that did not parse, held NaN/∞, or lacked the rate of turn.
    pub invalid: u64,
    /// Times the device was configured again after it came back.
    pub reconfigured: u64,
}

/// StatusWord bit 1: the device's orientation filter is valid (cleared on `imu/sample` when the
/// sample carries no orientation).
pub const STATUS_FILTER_VALID: u32 = 1 << 1;

/// One IMU measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// The packet counter.
    pub counter: u16,
    /// Sample time carried onto the host clock, ns.
    pub t_event_ns: u64,
    /// When the packet arrived, ns.
    pub t_rx_ns: u64,
    /// Roll, pitch, yaw in degrees, ENU (yaw counter-clockwise).
    pub euler_deg: [f64; 3],
    /// Rate of turn about the vertical, rad/s, counter-clockwise.
    pub yaw_rate_radps: f64,
    /// The status word.
    pub status: u32,
}

impl ImuReading {
    /// The `imu/sample` payload. A sample without orientation (the device sends no Euler
    /// angles) carries zeros there with the status word's "filter valid" bit cleared, never a
    /// NaN: every number on the bus is finite.
    pub fn to_payload(&self) -> ImuSample {
        let oriented = self.euler_deg.iter().all(|a| a.is_finite());
        let angle = |deg: f64| if oriented { deg.to_radians() } else { 0.0 };
        ImuSample {
            yaw_rate_radps: self.yaw_rate_radps,
            yaw_rad: angle(self.euler_deg[2]),
            roll_rad: angle(self.euler_deg[0]),
            pitch_rad: angle(self.euler_deg[1]),
            counter: u32::from(self.counter),
            status: if oriented {
                self.status
            } else {
                self.status & !STATUS_FILTER_VALID
            },
        }
    }
}

/// Settings of the driver.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSettings {
    /// Configure the device (`false`: passive, the device is already measuring).
    pub configure: bool,
    /// Output rate asked for, Hz.
    pub rate_hz: u16,
    /// Wait this long for each configuration reply.
    pub reply_timeout: Duration,
    /// Tries per configuration step.
    pub tries: u32,
}

impl Default for ImuSettings {
    /// Configure at 60 Hz (the paper's rate), 500 ms per reply, 3 tries.
    fn default() -> Self {
        Self {
            configure: true,
            rate_hz: 60,
            reply_timeout: Duration::from_millis(500),
            tries: 3,
        }
    }
}

/// An Xsens IMU on a link.
pub struct XbusImu<L: Link> {
    link: L,
    settings: ImuSettings,
    decoder: FrameDecoder,
    clock: DeviceClockMapper,
    last_counter: Option<u16>,
    last_skipped: u64,
    reconnects_seen: u64,
    device_id: Option<u32>,
    stats: ImuStats,
    host: std::sync::Arc<dyn agvloc_bus::clock::Clock>,
    /// When the bytes left in the decoder by a configuration request were received.
    carried_rx_ns: Option<u64>,
}

impl<L: Link> XbusImu<L> {
    /// A driver on `link`, stamping what it receives on the host's monotonic clock. Nothing
    /// is sent until [`Self::start`].
    pub fn new(link: L, settings: ImuSettings) -> Self {
        Self::with_clock(
            link,
            settings,
            std::sync::Arc::new(agvloc_bus::clock::MonotonicClock),
        )
    }

    /// A driver on `link` that takes the reception time of what it reads from `host` (a replay
    /// passes the recorded reception times). Nothing is sent until [`Self::start`].
    pub fn with_clock(
        link: L,
        settings: ImuSettings,
        host: std::sync::Arc<dyn agvloc_bus::clock::Clock>,
    ) -> Self {
        Self {
            host,
            carried_rx_ns: None,
            link,
            settings,
            decoder: FrameDecoder::default(),
            clock: DeviceClockMapper::new(DeviceClockConfig::u32_counter(10_000.0)),
            last_counter: None,
            last_skipped: 0,
            reconnects_seen: 0,
            device_id: None,
            stats: ImuStats::default(),
        }
    }

    /// The device id, once asked.
    pub fn device_id(&self) -> Option<u32> {
        self.device_id
    }

    /// The driver's counters.
    pub fn stats(&self) -> ImuStats {
        self.stats
    }

    /// The link.
    pub fn link(&self) -> &L {
        &self.link
    }

    /// Configures the device (or, passive, does nothing).
    pub fn start(&mut self) -> Result<(), ImuError> {
        if !self.settings.configure {
            return Ok(());
        }
        self.request(mid::GO_TO_CONFIG, &[], mid::GO_TO_CONFIG_ACK, "GoToConfig")?;
        let did = self.request(mid::REQ_DID, &[], mid::DEVICE_ID, "ReqDID")?;
        if let [a, b, c, d] = did[..] {
            self.device_id = Some(u32::from_be_bytes([a, b, c, d]));
        }
        let rate = self.settings.rate_hz;
        let mut cfg = [0u8; 32];
        let n = xbus::output_configuration(
            &[
                (data_id::PACKET_COUNTER, data_id::EVERY_PACKET),
                (data_id::SAMPLE_TIME_FINE, data_id::EVERY_PACKET),
                (data_id::EULER_ANGLES, rate),
                (data_id::RATE_OF_TURN, rate),
                (data_id::STATUS_WORD, rate),
            ],
            &mut cfg,
        )
        .unwrap_or(0);
        self.request(
            mid::SET_OUTPUT_CONFIGURATION,
            &cfg[..n],
            mid::SET_OUTPUT_CONFIGURATION_ACK,
            "SetOutputConfiguration",
        )?;
        self.request(
            mid::GO_TO_MEASUREMENT,
            &[],
            mid::GO_TO_MEASUREMENT_ACK,
            "GoToMeasurement",
        )?;
        self.last_counter = None;
        Ok(())
    }

    /// Sends a message and waits for the reply `want`, with retries; MTData2 arriving meanwhile
    /// is ignored.
    fn request(
        &mut self,
        m: u8,
        data: &[u8],
        want: u8,
        step: &'static str,
    ) -> Result<Vec<u8>, ImuError> {
        let mut frame = [0u8; 64];
        let n = xbus::encode(m, data, &mut frame).unwrap_or(0);
        for _ in 0..self.settings.tries {
            self.link.write_all(&frame[..n])?;
            let deadline = Instant::now() + self.settings.reply_timeout;
            let mut buf = [0u8; 512];
            while Instant::now() < deadline {
                let got = self.link.read(&mut buf, deadline - Instant::now())?;
                // All bytes go into the decoder first: what follows the reply (the first
                // MTData2 after GoToMeasurement) stays there for `poll`.
                for &b in &buf[..got] {
                    self.decoder.push(b);
                }
                if got > 0 {
                    self.carried_rx_ns = Some(self.host.now_ns());
                }
                while let Some(f) = self.decoder.next_frame() {
                    if f.mid == want {
                        return Ok(f.data.to_vec());
                    }
                    if f.mid == mid::ERROR {
                        return Err(ImuError::Refused {
                            port: self.link.describe(),
                            step,
                            code: f.data.first().copied().unwrap_or(0),
                        });
                    }
                }
            }
        }
        Err(ImuError::NoReply {
            port: self.link.describe(),
            step,
            tries: self.settings.tries,
        })
    }

    /// A reading (its event time still the reception time) and its device stamp, which
    /// [`Self::poll`] maps once the whole burst is observed.
    fn reading(&mut self, m: &MtData2, t_rx_ns: u64) -> Option<(ImuReading, Option<DeviceStamp>)> {
        let Some((rate, rate_frame)) = m.rate_of_turn_radps else {
            self.stats.invalid += 1;
            return None;
        };
        let counter = m.packet_counter.unwrap_or(0);
        if let (Some(last), Some(_)) = (self.last_counter, m.packet_counter) {
            let step = counter.wrapping_sub(last);
            if step == 0 {
                self.stats.duplicates += 1;
                return None;
            }
            if step < 0x8000 {
                self.stats.gaps += u64::from(step - 1);
            }
        }
        if m.packet_counter.is_some() {
            self.last_counter = Some(counter);
        }
        // ENU: z up, yaw counter-clockwise. NED: z down, yaw clockwise. NWU is ENU turned
        // by 90° about z: rates are the same, yaw is offset.
        let sign = if rate_frame == CoordinateFrame::Ned {
            -1.0
        } else {
            1.0
        };
        let euler_deg = match m.euler_deg {
            Some((e, CoordinateFrame::Ned)) => [e[0], -e[1], -e[2]],
            Some((e, CoordinateFrame::Nwu)) => [e[0], e[1], e[2] - 90.0],
            Some((e, CoordinateFrame::Enu)) => e,
            None => [f64::NAN; 3],
        };
        let stamp = m
            .sample_time_fine
            .map(|t| self.clock.observe(u64::from(t), t_rx_ns));
        self.stats.samples += 1;
        let reading = ImuReading {
            counter,
            t_event_ns: t_rx_ns,
            t_rx_ns,
            euler_deg,
            yaw_rate_radps: sign * rate[2],
            status: m.status_word.unwrap_or(0),
        };
        Some((reading, stamp))
    }

    /// Reads what has arrived, waiting up to `timeout`, and appends the samples to `out`. After
    /// the device comes back from a disconnect it is configured again (unless passive).
    pub fn poll(&mut self, timeout: Duration, out: &mut Vec<ImuReading>) -> Result<(), ImuError> {
        let mut buf = [0u8; 1024];
        let n = match self.link.read(&mut buf, timeout) {
            Ok(n) => n,
            Err(LinkError::Disconnected { .. }) => return Ok(()), // counted by the link
            Err(e) => return Err(e.into()),
        };
        if self.link.stats().reconnects > self.reconnects_seen {
            self.reconnects_seen = self.link.stats().reconnects;
            self.last_counter = None;
            if self.settings.configure {
                self.stats.reconfigured += 1;
                self.start()?;
            }
        }
        // Frames that came whole with a configuration reply are the burst of that reply's
        // chunk, at its reception time (as a replay of the traffic sees them).
        if let Some(t) = self.carried_rx_ns.take() {
            self.burst(t, out);
        }
        let t_rx = self.host.now_ns();
        for &b in &buf[..n] {
            self.decoder.push(b);
        }
        self.burst(t_rx, out);
        let s = self.decoder.stats();
        self.stats.checksum = s.checksum_errors;
        if s.skipped_bytes > self.last_skipped {
            self.stats.resync += 1;
            self.last_skipped = s.skipped_bytes;
        }
        Ok(())
    }

    /// Decodes the frames complete in the decoder, received at `t_rx`, into `out`.
    fn burst(&mut self, t_rx: u64, out: &mut Vec<ImuReading>) {
        let mut burst: Vec<(ImuReading, Option<DeviceStamp>)> = Vec::new();
        while let Some(f) = self.decoder.next_frame() {
            if f.mid != mid::MT_DATA2 {
                continue;
            }
            let parsed = xbus::parse_mtdata2(f.data);
            match parsed {
                Ok(m) => burst.extend(self.reading(&m, t_rx)),
                Err(e) => {
                    tracing::debug!(error = %e, "MTData2 rejected");
                    self.stats.invalid += 1;
                }
            }
        }
        for (mut r, stamp) in burst {
            if let Some(st) = stamp {
                r.t_event_ns = self.clock.host_time(st);
            }
            out.push(r);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agvloc_mocks::faults::{Fault, FaultPlan};
    use agvloc_mocks::imu::{ImuConfig, SimImu};
    use agvloc_mocks::serial_device::SerialDevice;
    use agvloc_serial::MemoryLink;

    fn run_sim(config: ImuConfig) -> (MemoryLink, std::thread::JoinHandle<SimImu>) {
        let (a, mut b) = MemoryLink::pair();
        let sim = std::thread::spawn(move || {
            let mut sim = SimImu::new(config);
            let mut buf = [0u8; 256];
            let mut out = Vec::new();
            while let Ok(n) = b.read(&mut buf, Duration::from_millis(1)) {
                out.clear();
                let now = Instant::now();
                sim.on_bytes(&buf[..n], now, &mut out);
                sim.tick(now, &mut out);
                if !out.is_empty() && b.write_all(&out).is_err() {
                    break;
                }
            }
            sim
        });
        (a, sim)
    }

    fn settings() -> ImuSettings {
        ImuSettings {
            reply_timeout: Duration::from_secs(5),
            rate_hz: 200,
            ..Default::default()
        }
    }

    #[test]
    fn configures_then_streams_with_the_device_values() {
        let (link, sim) = run_sim(ImuConfig {
            yaw_rate_radps: 0.125,
            ..Default::default()
        });
        let mut imu = XbusImu::new(link, settings());
        imu.start().unwrap();
        assert_eq!(imu.device_id(), Some(0x0123_4567));
        let mut got = Vec::new();
        while got.len() < 50 {
            imu.poll(Duration::from_millis(50), &mut got).unwrap();
        }
        assert_eq!(
            got[0].counter, 0,
            "the first packet after GoToMeasurement is kept"
        );
        assert!(got.iter().all(|r| r.yaw_rate_radps == 0.125));
        assert_eq!(got[0].euler_deg[0], 0.5);
        assert!(got.windows(2).all(|w| w[1].counter == w[0].counter + 1));
        assert!(got.windows(2).all(|w| w[1].t_event_ns > w[0].t_event_ns));
        assert_eq!(imu.stats().gaps, 0);
        drop(imu);
        let sim = sim.join().unwrap();
        assert_eq!(
            &sim.received[..4],
            &[
                mid::GO_TO_CONFIG,
                mid::REQ_DID,
                mid::SET_OUTPUT_CONFIGURATION,
                mid::GO_TO_MEASUREMENT
            ]
        );
    }

    #[test]
    fn every_fault_is_counted_and_nothing_invalid_gets_through() {
        let faults = FaultPlan::none()
            .at(3, Fault::Corrupt)
            .at(6, Fault::Drop)
            .at(9, Fault::Garbage)
            .at(12, Fault::Duplicate)
            .at(15, Fault::OutOfRange)
            .at(18, Fault::Truncate)
            .at(21, Fault::BadMagic);
        let (link, sim) = run_sim(ImuConfig {
            start_measuring: true,
            rate_hz: 500.0,
            freeze_after: Some(30),
            faults,
            ..Default::default()
        });
        let mut imu = XbusImu::new(
            link,
            ImuSettings {
                configure: false,
                ..settings()
            },
        );
        let mut got = Vec::new();
        // 30 packets, of which 3 corrupt, 6 dropped, 15 NaN, 18 cut short, 21 foreign-bus are
        // lost and 12 comes twice: 25 samples.
        while got.len() < 25 {
            imu.poll(Duration::from_millis(50), &mut got).unwrap();
        }
        let counters: Vec<u16> = got.iter().map(|r| r.counter).collect();
        let expected: Vec<u16> = (0..30)
            .filter(|k| ![3, 6, 15, 18, 21].contains(k))
            .collect();
        assert_eq!(counters, expected);
        assert!(got.iter().all(|r| r.yaw_rate_radps.is_finite()));
        let s = imu.stats();
        assert_eq!(s.duplicates, 1);
        assert_eq!(s.invalid, 1, "the NaN packet");
        assert_eq!(s.gaps, 5, "3, 6, 15, 18 and 21 missing");
        assert!(s.checksum >= 2, "the corrupt one and the cut one: {s:?}");
        assert!(s.resync >= 1);
        drop(imu);
        sim.join().unwrap();
    }
}

//! A simulated Xsens IMU speaking XBus: it answers the configuration messages and, in
//! measurement mode, streams MTData2 (PacketCounter, SampleTimeFine, EulerAngles, RateOfTurn,
//! StatusWord) at its output rate, from a yaw rate the test or the world simulator sets.

use crate::faults::{Fault, FaultPlan};
use crate::serial_device::SerialDevice;
use agvloc_protocols::xbus::{self, data_id, mid, FrameDecoder, MtData2Writer};
use std::time::{Duration, Instant};

/// Settings of the simulated IMU.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuConfig {
    /// The device id it reports.
    pub device_id: u32,
    /// Starts measuring without being configured (a device left in measurement mode).
    pub start_measuring: bool,
    /// Output rate, Hz (60 as in the paper; SetOutputConfiguration changes it).
    pub rate_hz: f64,
    /// Its sample clock runs fast by this much, parts per million.
    pub clock_drift_ppm: f64,
    /// Yaw rate, rad/s (counter-clockwise, ENU).
    pub yaw_rate_radps: f64,
    /// Faults on the MTData2 packets, by packet index.
    pub faults: FaultPlan,
    /// Stop after this many packets (a frozen device); `None`: never.
    pub freeze_after: Option<u64>,
}

impl Default for ImuConfig {
    fn default() -> Self {
        Self {
            device_id: 0x0123_4567,
            start_measuring: false,
            rate_hz: 60.0,
            clock_drift_ppm: 40.0,
            yaw_rate_radps: 0.0,
            faults: FaultPlan::none(),
            freeze_after: None,
        }
    }
}

/// A yaw rate that changes with time: what the gyro measures at a sampling instant, rad/s
/// (the world simulator's truth with the gyro's errors).
#[derive(Clone)]
pub struct RateSource(pub std::sync::Arc<dyn Fn(Instant) -> f64 + Send + Sync>);

impl std::fmt::Debug for RateSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RateSource")
    }
}

/// The simulated IMU's state.
#[derive(Debug, Clone)]
pub struct SimImu {
    config: ImuConfig,
    rate_source: Option<RateSource>,
    decoder: FrameDecoder,
    measuring: bool,
    started: Option<Instant>,
    /// The packet counter when measurement started: packets are due from then on.
    started_at_packet: u64,
    next_packet: u64,
    yaw_rad: f64,
    last_t_s: f64,
    /// Messages received, by MID.
    pub received: Vec<u8>,
    /// MTData2 packets sent (faults included).
    pub packets: u64,
}

impl SimImu {
    /// An IMU with `config`.
    pub fn new(config: ImuConfig) -> Self {
        Self {
            measuring: config.start_measuring,
            config,
            rate_source: None,
            decoder: FrameDecoder::default(),
            started: None,
            started_at_packet: 0,
            next_packet: 0,
            yaw_rad: 0.0,
            last_t_s: 0.0,
            received: Vec::new(),
            packets: 0,
        }
    }

    /// Sets the yaw rate from now on.
    pub fn set_yaw_rate(&mut self, radps: f64) {
        self.config.yaw_rate_radps = radps;
    }

    /// Measures the yaw rate `source` gives at each packet's sampling instant from now on.
    pub fn set_rate_source(&mut self, source: RateSource) {
        self.rate_source = Some(source);
    }

    fn frame(mid_: u8, data: &[u8], out: &mut Vec<u8>) {
        let mut buf = [0u8; xbus::MAX_FRAME];
        if let Ok(n) = xbus::encode(mid_, data, &mut buf) {
            out.extend_from_slice(&buf[..n]);
        }
    }

    /// The MTData2 packet `k` at device time `t_s`.
    fn packet(&mut self, k: u64, t_s: f64, at: Instant, out: &mut Vec<u8>) {
        if let Some(s) = &self.rate_source {
            let w = (s.0)(at);
            if w.is_finite() {
                self.config.yaw_rate_radps = w;
            }
        }
        self.yaw_rad += self.config.yaw_rate_radps * (t_s - self.last_t_s);
        self.last_t_s = t_s;
        let yaw = (self.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        let mut rate = self.config.yaw_rate_radps;
        let fault = self.config.faults.fault(k);
        if fault == Some(Fault::OutOfRange) {
            rate = f64::NAN;
        }
        let ticks = (t_s * 10_000.0 * (1.0 + self.config.clock_drift_ppm * 1e-6)) as u64;
        let mut data = [0u8; 128];
        let mut w = MtData2Writer::new(&mut data);
        let _ = w.bytes(data_id::PACKET_COUNTER, &(k as u16).to_be_bytes());
        let _ = w.bytes(data_id::SAMPLE_TIME_FINE, &(ticks as u32).to_be_bytes());
        let _ = w.floats(data_id::EULER_ANGLES, &[0.5, -0.25, yaw.to_degrees()]);
        let _ = w.floats(data_id::RATE_OF_TURN, &[0.0, 0.0, rate]);
        let _ = w.bytes(data_id::STATUS_WORD, &3u32.to_be_bytes());
        let n = w.len();
        let mut frame = Vec::new();
        Self::frame(mid::MT_DATA2, &data[..n], &mut frame);
        self.packets += 1;
        match fault {
            None | Some(Fault::OutOfRange) | Some(Fault::Reorder) => out.extend_from_slice(&frame),
            Some(Fault::Drop) => {}
            Some(Fault::Duplicate) => {
                out.extend_from_slice(&frame);
                out.extend_from_slice(&frame);
            }
            Some(Fault::Corrupt) => {
                let i = frame.len() / 2;
                frame[i] ^= 0x40;
                out.extend_from_slice(&frame);
            }
            Some(Fault::Garbage) => {
                // A false preamble claiming a long frame, then the real one.
                out.extend_from_slice(&[0x13, 0xFA, 0xFF, 0x36, 0x50, 0x01]);
                out.extend_from_slice(&frame);
            }
            Some(Fault::Truncate) => out.extend_from_slice(&frame[..frame.len() / 2]),
            Some(Fault::BadMagic) => {
                frame[1] = 0x01; // another bus id
                out.extend_from_slice(&frame);
            }
        }
    }
}

impl SerialDevice for SimImu {
    fn on_bytes(&mut self, bytes: &[u8], _now: Instant, out: &mut Vec<u8>) {
        for &b in bytes {
            self.decoder.push(b);
            while let Some(f) = self.decoder.next_frame() {
                let (m, data) = (f.mid, f.data.to_vec());
                self.received.push(m);
                match m {
                    mid::GO_TO_CONFIG => {
                        self.measuring = false;
                        Self::frame(mid::GO_TO_CONFIG_ACK, &[], out);
                    }
                    mid::REQ_DID => {
                        Self::frame(mid::DEVICE_ID, &self.config.device_id.to_be_bytes(), out)
                    }
                    mid::SET_OUTPUT_CONFIGURATION if !self.measuring => {
                        // The rate of the Euler/rate-of-turn items sets the output rate.
                        for item in data.chunks_exact(4) {
                            let id = u16::from_be_bytes([item[0], item[1]]) & 0xFFF0;
                            let rate = u16::from_be_bytes([item[2], item[3]]);
                            if (id == data_id::RATE_OF_TURN || id == data_id::EULER_ANGLES)
                                && rate != data_id::EVERY_PACKET
                                && rate > 0
                            {
                                self.config.rate_hz = f64::from(rate);
                            }
                        }
                        Self::frame(mid::SET_OUTPUT_CONFIGURATION_ACK, &data, out);
                    }
                    mid::GO_TO_MEASUREMENT => {
                        self.measuring = true;
                        self.started = None;
                        // The counter carries on; the next packet is due at once, not after
                        // as many periods as the device has sent packets before.
                        self.started_at_packet = self.next_packet;
                        Self::frame(mid::GO_TO_MEASUREMENT_ACK, &[], out);
                    }
                    mid::RESET => Self::frame(mid::RESET_ACK, &[], out),
                    _ => Self::frame(mid::ERROR, &[0x04], out),
                }
            }
        }
    }

    fn tick(&mut self, now: Instant, out: &mut Vec<u8>) {
        if !self.measuring {
            return;
        }
        let start = *self.started.get_or_insert(now);
        let period = Duration::from_secs_f64(1.0 / self.config.rate_hz.max(1.0));
        while start + period.mul_f64((self.next_packet - self.started_at_packet) as f64) <= now {
            if self
                .config
                .freeze_after
                .is_some_and(|n| self.next_packet >= n)
            {
                return;
            }
            let k = self.next_packet;
            self.next_packet += 1;
            let t_s = k as f64 / self.config.rate_hz.max(1.0);
            let at = start + period.mul_f64((k - self.started_at_packet) as f64);
            self.packet(k, t_s, at, out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(m: u8) -> Vec<u8> {
        let mut f = [0u8; 16];
        let n = xbus::encode(m, &[], &mut f).unwrap_or(0);
        f[..n].to_vec()
    }

    #[test]
    fn a_reconfigured_imu_streams_again_at_once() {
        let mut imu = SimImu::new(ImuConfig {
            start_measuring: true,
            ..Default::default()
        });
        let t0 = Instant::now();
        let mut out = Vec::new();
        // A minute of measuring: thousands of packets.
        imu.tick(t0, &mut out);
        imu.tick(t0 + Duration::from_secs(60), &mut out);
        let sent = imu.packets;
        assert!(sent > 3000, "{sent}");
        // Configured again a while later (a driver restarted), then measuring.
        let t1 = t0 + Duration::from_secs(70);
        out.clear();
        imu.on_bytes(&command(mid::GO_TO_CONFIG), t1, &mut out);
        imu.on_bytes(&command(mid::GO_TO_MEASUREMENT), t1, &mut out);
        imu.tick(t1, &mut out);
        imu.tick(t1 + Duration::from_millis(100), &mut out);
        let more = imu.packets - sent;
        assert!(
            (5..=8).contains(&more),
            "{more} packets in the first 100 ms at 60 Hz"
        );
    }
}

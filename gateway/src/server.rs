//! The Modbus TCP server of register map v1 (tokio-modbus), hardened: at most `max_clients`
//! connections at once, an idle timeout, a per-connection request-rate limit, writes only when
//! enabled and only from the allow-list, and a malformed frame closes only its own connection.
//! Every refusal is counted in [`Stats`].

use crate::config::GatewayConfig;
use crate::map::{
    self, Command, Snapshot, COMMAND_LEN, COMMAND_START, POSE_BLOCK_LEN, RESULT_REGISTER,
};
use agvloc_bus::payload::FusionPose;
use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_modbus::prelude::{ExceptionCode, Request, Response, SlaveRequest};

/// Counters of the server, all since start.
#[derive(Debug, Default)]
pub struct Stats {
    /// Connections accepted.
    pub connections: AtomicU64,
    /// Connections open now.
    pub open: AtomicUsize,
    /// The most connections served at once (never above `max_clients`).
    pub peak_open: AtomicUsize,
    /// Connections refused: more than `max_clients` at once.
    pub refused: AtomicU64,
    /// Connections closed for a malformed frame (bad MBAP header, length, protocol id).
    pub malformed: AtomicU64,
    /// Connections closed after `idle_timeout_s` without a request.
    pub idle_closed: AtomicU64,
    /// Requests answered with "server device busy" for exceeding the rate limit.
    pub rate_limited: AtomicU64,
    /// Requests answered.
    pub requests: AtomicU64,
    /// Requests answered with an exception.
    pub exceptions: AtomicU64,
    /// Writes refused (disabled, not on the allow-list, read-only registers).
    pub writes_refused: AtomicU64,
    /// Commands executed (a new sequence value in register 107).
    pub commands: AtomicU64,
}

/// [`Stats`] as numbers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StatsSnapshot {
    /// See [`Stats::connections`].
    pub connections: u64,
    /// See [`Stats::open`].
    pub open: usize,
    /// See [`Stats::peak_open`].
    pub peak_open: usize,
    /// See [`Stats::refused`].
    pub refused: u64,
    /// See [`Stats::malformed`].
    pub malformed: u64,
    /// See [`Stats::idle_closed`].
    pub idle_closed: u64,
    /// See [`Stats::rate_limited`].
    pub rate_limited: u64,
    /// See [`Stats::requests`].
    pub requests: u64,
    /// See [`Stats::exceptions`].
    pub exceptions: u64,
    /// See [`Stats::writes_refused`].
    pub writes_refused: u64,
    /// See [`Stats::commands`].
    pub commands: u64,
}

impl Stats {
    /// The counters now.
    pub fn snapshot(&self) -> StatsSnapshot {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        StatsSnapshot {
            connections: g(&self.connections),
            open: self.open.load(Ordering::Relaxed),
            peak_open: self.peak_open.load(Ordering::Relaxed),
            refused: g(&self.refused),
            malformed: g(&self.malformed),
            idle_closed: g(&self.idle_closed),
            rate_limited: g(&self.rate_limited),
            requests: g(&self.requests),
            exceptions: g(&self.exceptions),
            writes_refused: g(&self.writes_refused),
            commands: g(&self.commands),
        }
    }
}

/// What the bus side tells the server, and what the server hands the bus side.
#[derive(Debug)]
pub struct State {
    /// The newest pose, its event time (host ns), and when it arrived (for staleness).
    pub pose: Option<(FusionPose, u64, Instant)>,
    /// Poses received so far.
    pub poses_received: u64,
    /// The newest `health` report of each node (status, when it arrived).
    pub health: HashMap<String, (u32, Instant)>,
    /// Holding registers 100–108.
    pub command: [u16; COMMAND_LEN as usize],
    /// The last command sequence value executed (register 107).
    pub executed_sequence: Option<u16>,
    /// Commands waiting for the bus side to forward them, with their sequence value.
    pub outbox: Vec<(Command, u16)>,
}

impl Default for State {
    fn default() -> Self {
        let mut command = [0u16; COMMAND_LEN as usize];
        command[(RESULT_REGISTER - COMMAND_START) as usize] = map::result::NONE_YET;
        Self {
            pose: None,
            poses_received: 0,
            health: HashMap::new(),
            command,
            executed_sequence: None,
            outbox: Vec::new(),
        }
    }
}

/// The state shared by the server and the bus side.
#[derive(Debug, Default)]
pub struct Shared {
    /// The state, under one lock: a read takes one consistent snapshot.
    pub state: Mutex<State>,
    /// The counters.
    pub stats: Stats,
}

/// Node names whose `health` sets the device bits (docs/gateway.md).
const CAMERA_NODES: &[&str] = &["vision", "camera"];

impl Shared {
    /// Takes a snapshot for the pose block.
    pub fn snapshot(&self, config: &GatewayConfig) -> Snapshot {
        let state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let stale_after = Duration::from_secs_f64(config.stale_ms as f64 * 1e-3);
        let fresh_health = Duration::from_secs(3);
        let ok = |names: &[&str]| {
            names.iter().any(|n| {
                state.health.get(*n).is_some_and(|(status, at)| {
                    *status != agvloc_bus::payload::HEALTH_FAULT && at.elapsed() < fresh_health
                })
            })
        };
        Snapshot {
            pose: state.pose.map(|(p, t, _)| (p, t)),
            poses_received: state.poses_received,
            stale: state
                .pose
                .is_none_or(|(_, _, at)| at.elapsed() > stale_after),
            devices: map::DeviceHealth {
                camera: ok(CAMERA_NODES),
                platform: ok(&["platform"]),
                imu: ok(&["imu"]),
                odometry: ok(&["plc"]),
            },
            calibrated: config.calibrated,
        }
    }
}

/// The per-connection Modbus service.
struct Connection {
    shared: Arc<Shared>,
    config: Arc<GatewayConfig>,
    peer: SocketAddr,
    bucket: Mutex<(f64, Instant)>,
    _guard: OpenGuard,
}

/// Counts a connection as open while it lives.
struct OpenGuard(Arc<Shared>);
impl Drop for OpenGuard {
    fn drop(&mut self) {
        self.0.stats.open.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A range `[addr, addr + count)` inside `[start, start + len)`; crossing the end is refused.
fn within(addr: u16, count: u16, start: u16, len: u16) -> bool {
    count > 0
        && addr >= start
        && addr
            .checked_add(count)
            .is_some_and(|end| end <= start + len)
}

impl Connection {
    fn rate_ok(&self) -> bool {
        let rate = self.config.max_requests_per_s;
        let mut b = self.bucket.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        let refill = now.duration_since(b.1).as_secs_f64() * rate;
        b.0 = (b.0 + refill).min(rate.max(1.0));
        b.1 = now;
        if b.0 >= 1.0 {
            b.0 -= 1.0;
            true
        } else {
            false
        }
    }

    fn read(&self, addr: u16, count: u16, holding: bool) -> Result<Vec<u16>, ExceptionCode> {
        if within(addr, count, 0, POSE_BLOCK_LEN) {
            let block =
                map::pose_block(&self.shared.snapshot(&self.config), self.config.word_order);
            return Ok(block[addr as usize..(addr + count) as usize].to_vec());
        }
        if holding && within(addr, count, COMMAND_START, COMMAND_LEN) {
            let state = self.shared.state.lock().unwrap_or_else(|p| p.into_inner());
            let i = (addr - COMMAND_START) as usize;
            return Ok(state.command[i..i + count as usize].to_vec());
        }
        Err(ExceptionCode::IllegalDataAddress)
    }

    fn write(&self, addr: u16, values: &[u16]) -> Result<(), ExceptionCode> {
        let refuse = |e| {
            self.shared
                .stats
                .writes_refused
                .fetch_add(1, Ordering::Relaxed);
            Err(e)
        };
        let count = u16::try_from(values.len()).unwrap_or(u16::MAX);
        let in_pose = within(addr, count, 0, POSE_BLOCK_LEN);
        let in_cmd = within(addr, count, COMMAND_START, COMMAND_LEN);
        if !in_pose && !in_cmd {
            return refuse(ExceptionCode::IllegalDataAddress);
        }
        // An IPv4 PLC reaching a dual-stack socket shows as ::ffff:a.b.c.d.
        let peer = self.peer.ip().to_canonical();
        if !self.config.writes_enabled
            || !self
                .config
                .write_allow
                .iter()
                .any(|a| a.to_canonical() == peer)
            || in_pose
            || addr + count > RESULT_REGISTER
        {
            return refuse(ExceptionCode::IllegalFunction);
        }
        let mut state = self.shared.state.lock().unwrap_or_else(|p| p.into_inner());
        let i = (addr - COMMAND_START) as usize;
        state.command[i..i + values.len()].copy_from_slice(values);
        let seq_index = (107 - COMMAND_START) as usize;
        let touches_seq = (addr..addr + count).contains(&107);
        let seq = state.command[seq_index];
        if touches_seq && state.executed_sequence != Some(seq) {
            state.executed_sequence = Some(seq);
            let mut regs = [0u16; COMMAND_LEN as usize];
            regs.copy_from_slice(&state.command);
            let result_index = (RESULT_REGISTER - COMMAND_START) as usize;
            match map::decode_command(&regs) {
                Ok(c) => {
                    state.outbox.push((c, seq));
                    state.command[result_index] = map::result::PENDING;
                    self.shared.stats.commands.fetch_add(1, Ordering::Relaxed);
                }
                Err(code) => {
                    state.command[result_index] = code;
                    drop(state);
                    return refuse(ExceptionCode::IllegalDataValue);
                }
            }
        }
        Ok(())
    }

    fn handle(&self, req: SlaveRequest<'static>) -> Result<Response, ExceptionCode> {
        self.answer(req.slave, req.request)
    }

    fn answer(&self, unit: u8, request: Request<'static>) -> Result<Response, ExceptionCode> {
        if !self.config.unit_ids.contains(&unit) {
            return Err(ExceptionCode::GatewayTargetDevice);
        }
        if !self.rate_ok() {
            self.shared
                .stats
                .rate_limited
                .fetch_add(1, Ordering::Relaxed);
            return Err(ExceptionCode::ServerDeviceBusy);
        }
        match request {
            Request::ReadHoldingRegisters(a, n) => {
                self.read(a, n, true).map(Response::ReadHoldingRegisters)
            }
            Request::ReadInputRegisters(a, n) => {
                self.read(a, n, false).map(Response::ReadInputRegisters)
            }
            Request::WriteSingleRegister(a, v) => self
                .write(a, &[v])
                .map(|()| Response::WriteSingleRegister(a, v)),
            Request::WriteMultipleRegisters(a, v) => {
                let n = u16::try_from(v.len()).unwrap_or(u16::MAX);
                self.write(a, &v)
                    .map(|()| Response::WriteMultipleRegisters(a, n))
            }
            _ => Err(ExceptionCode::IllegalFunction),
        }
    }
}

impl tokio_modbus::server::Service for Connection {
    type Request = SlaveRequest<'static>;
    type Response = Response;
    type Exception = ExceptionCode;
    type Future = std::future::Ready<Result<Response, ExceptionCode>>;

    fn call(&self, req: Self::Request) -> Self::Future {
        let r = self.handle(req);
        self.shared.stats.requests.fetch_add(1, Ordering::Relaxed);
        if r.is_err() {
            self.shared.stats.exceptions.fetch_add(1, Ordering::Relaxed);
        }
        std::future::ready(r)
    }
}

/// How the server answers one request of client `peer` to unit `unit` (for tests and the fuzz
/// target: the same code a connection runs, without the socket; no rate limit).
pub fn answer(
    shared: &Arc<Shared>,
    config: &Arc<GatewayConfig>,
    peer: SocketAddr,
    unit: u8,
    request: Request<'static>,
) -> Result<Response, ExceptionCode> {
    shared.stats.open.fetch_add(1, Ordering::Relaxed);
    let c = Connection {
        shared: shared.clone(),
        config: Arc::new(GatewayConfig {
            max_requests_per_s: 1e9,
            ..(**config).clone()
        }),
        peer,
        bucket: Mutex::new((1e9, Instant::now())),
        _guard: OpenGuard(shared.clone()),
    };
    c.answer(unit, request)
}

/// The largest MBAP length field Modbus allows: a PDU of 253 bytes plus the unit id.
pub const MAX_MBAP_LENGTH: u16 = 254;

/// Follows the MBAP frames of a byte stream and refuses a header that no Modbus client
/// sends: a protocol id other than 0, or a length of 0 or beyond [`MAX_MBAP_LENGTH`] (the
/// codec would wait for up to 64 KiB of it).
#[derive(Debug, Default)]
pub struct MbapGuard {
    header: [u8; 6],
    have: usize,
    body_left: usize,
}

impl MbapGuard {
    /// Takes the next bytes of the stream and returns how many frames they completed; `Err`
    /// describes the first bad header.
    pub fn feed(&mut self, mut bytes: &[u8]) -> Result<usize, String> {
        let mut frames = 0;
        while !bytes.is_empty() {
            if self.body_left > 0 {
                let n = self.body_left.min(bytes.len());
                self.body_left -= n;
                bytes = &bytes[n..];
                if self.body_left == 0 {
                    frames += 1;
                }
                continue;
            }
            let n = (6 - self.have).min(bytes.len());
            self.header[self.have..self.have + n].copy_from_slice(&bytes[..n]);
            self.have += n;
            bytes = &bytes[n..];
            if self.have == 6 {
                self.have = 0;
                let protocol = u16::from_be_bytes([self.header[2], self.header[3]]);
                let len = u16::from_be_bytes([self.header[4], self.header[5]]);
                if protocol != 0 {
                    return Err(format!("protocol id {protocol}, not 0 (Modbus)"));
                }
                if len == 0 || len > MAX_MBAP_LENGTH {
                    return Err(format!("MBAP length {len}, not 1..={MAX_MBAP_LENGTH}"));
                }
                self.body_left = usize::from(len);
            }
        }
        Ok(frames)
    }
}

/// A TCP stream that fails with `TimedOut` after `idle` without a byte from the client, and
/// with `InvalidData` on a malformed MBAP header, so that tokio-modbus's request loop ends and
/// the connection closes.
struct IdleStream {
    inner: TcpStream,
    idle: Duration,
    deadline: Pin<Box<tokio::time::Sleep>>,
    shared: Arc<Shared>,
    guard: MbapGuard,
}

impl AsyncRead for IdleStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.inner).poll_read(cx, buf) {
            Poll::Ready(r) => {
                if buf.filled().len() > before {
                    let fresh = buf.filled()[before..].to_vec();
                    match self.guard.feed(&fresh) {
                        // Only a whole request counts as activity: a byte now and then (a
                        // slowloris) does not keep a connection open.
                        Ok(frames) if frames > 0 => {
                            let next = tokio::time::Instant::now() + self.idle;
                            self.deadline.as_mut().reset(next);
                        }
                        Ok(_) => {}
                        Err(e) => {
                            return Poll::Ready(Err(std::io::Error::new(
                                std::io::ErrorKind::InvalidData,
                                e,
                            )))
                        }
                    }
                }
                Poll::Ready(r)
            }
            Poll::Pending => self.poll_idle(cx).map(Err),
        }
    }
}

impl IdleStream {
    /// `Ready(error)` once the connection has gone without a request for the idle timeout.
    fn poll_idle(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Error> {
        match self.deadline.as_mut().poll(cx) {
            Poll::Ready(()) => {
                self.shared
                    .stats
                    .idle_closed
                    .fetch_add(1, Ordering::Relaxed);
                Poll::Ready(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "idle connection closed",
                ))
            }
            Poll::Pending => Poll::Pending,
        }
    }
}

impl AsyncWrite for IdleStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        // A client that sends requests but never reads the answers stalls the write: the
        // idle deadline ends it too, or it would hold its slot for good.
        match Pin::new(&mut self.inner).poll_write(cx, buf) {
            Poll::Pending => self.poll_idle(cx).map(Err),
            r => r,
        }
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        match Pin::new(&mut self.inner).poll_flush(cx) {
            Poll::Pending => self.poll_idle(cx).map(Err),
            r => r,
        }
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

/// Serves register map v1 on `listener` until `stop` resolves.
pub async fn serve(
    listener: TcpListener,
    config: Arc<GatewayConfig>,
    shared: Arc<Shared>,
    stop: impl Future<Output = ()> + Send + Sync + 'static,
) -> std::io::Result<()> {
    let server = tokio_modbus::server::tcp::Server::new(listener);
    let on_connected = |stream: TcpStream, peer: SocketAddr| {
        let shared = shared.clone();
        let config = config.clone();
        async move {
            shared.stats.connections.fetch_add(1, Ordering::Relaxed);
            let open = shared.stats.open.fetch_add(1, Ordering::Relaxed) + 1;
            let guard = OpenGuard(shared.clone());
            if open > config.max_clients {
                shared.stats.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%peer, open, "too many Modbus clients: refused");
                return Ok(None);
            }
            shared.stats.peak_open.fetch_max(open, Ordering::Relaxed);
            let _ = stream.set_nodelay(true);
            let idle = Duration::from_secs_f64(config.idle_timeout_s);
            let transport = IdleStream {
                inner: stream,
                idle,
                deadline: Box::pin(tokio::time::sleep(idle)),
                shared: shared.clone(),
                guard: MbapGuard::default(),
            };
            let service = Connection {
                shared,
                config,
                peer,
                bucket: Mutex::new((0.0, Instant::now())),
                _guard: guard,
            };
            {
                let rate = service.config.max_requests_per_s.max(1.0);
                if let Ok(mut b) = service.bucket.lock() {
                    b.0 = rate;
                }
            }
            Ok(Some((service, transport)))
        }
    };
    let errors = shared.clone();
    let on_error = move |e: std::io::Error| {
        // The codec refuses a bad MBAP header, length or PDU with InvalidData; resets and
        // timeouts are the peer's business.
        if e.kind() == std::io::ErrorKind::InvalidData {
            errors.stats.malformed.fetch_add(1, Ordering::Relaxed);
        }
        tracing::debug!(error = %e, "Modbus connection closed");
    };
    server
        .serve_until(&on_connected, on_error, stop)
        .await
        .map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mbap_guard_refuses_what_no_client_sends() {
        let mut g = MbapGuard::default();
        let frame = [0, 1, 0, 0, 0, 6, 1, 3, 0, 0, 0, 24];
        let mut frames = 0;
        for b in frame.iter().chain(&frame) {
            frames += g.feed(&[*b]).unwrap();
        }
        assert_eq!(frames, 2, "byte by byte");
        assert_eq!(
            g.feed(&[&frame[..], &frame[..], &frame[..3]].concat()),
            Ok(2)
        );
        assert_eq!(g.feed(&frame[3..]), Ok(1));
        assert!(MbapGuard::default()
            .feed(&[0, 1, 0, 7, 0, 6])
            .unwrap_err()
            .contains("protocol"));
        assert!(MbapGuard::default()
            .feed(&[0, 1, 0, 0, 0x07, 0xD0])
            .unwrap_err()
            .contains("2000"));
        assert!(MbapGuard::default().feed(&[0, 1, 0, 0, 0, 0]).is_err());
    }

    #[test]
    fn ranges_inside_a_block_only() {
        assert!(within(0, 24, 0, 24));
        assert!(within(23, 1, 0, 24));
        assert!(!within(23, 2, 0, 24), "crosses the end");
        assert!(!within(0, 0, 0, 24));
        assert!(!within(65_535, 2, 0, 24), "no overflow");
        assert!(within(100, 9, 100, 9));
        assert!(!within(99, 2, 100, 9));
    }
}

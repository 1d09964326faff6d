//! Where telegrams come from: a UDP socket, a TCP listener the PLC connects to, or anything
//! else that yields received chunks (a replay of `raw/plc`).

use std::io::Read;
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

/// Bytes as they arrived.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chunk {
    /// The bytes: one datagram, or what one TCP read returned.
    pub bytes: Vec<u8>,
    /// Who sent them.
    pub from: Option<SocketAddr>,
    /// When they were received, host ns, if the receiver knows better than "now" (a replay).
    pub t_rx_ns: Option<u64>,
}

/// How the telegrams are framed on this receiver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Framing {
    /// One telegram per datagram.
    Datagram,
    /// Back-to-back telegrams in a byte stream.
    Stream,
}

/// A source of received telegram bytes.
pub trait Receiver: Send {
    /// How its chunks are framed.
    fn framing(&self) -> Framing;
    /// The next chunk, waiting up to `timeout`; `None` if nothing came.
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<Chunk>>;
    /// The local address it listens on.
    fn local_addr(&self) -> Option<SocketAddr>;
    /// Whether no more chunks will ever come (the end of a replay).
    fn ended(&self) -> bool {
        false
    }
    /// Connections accepted so far (a stream receiver); a change means a new stream.
    fn connections(&self) -> u64 {
        0
    }
    /// What happened to a stream receiver's connections.
    fn connection_stats(&self) -> ConnectionStats {
        ConnectionStats::default()
    }
}

/// `udp://HOST:PORT` or `tcp://HOST:PORT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Listen {
    /// Receive datagrams on this address.
    Udp(SocketAddr),
    /// Accept a TCP connection from the PLC on this address.
    Tcp(SocketAddr),
}

impl std::str::FromStr for Listen {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (scheme, addr) = s
            .split_once("://")
            .ok_or_else(|| format!("{s:?}: expected udp://HOST:PORT or tcp://HOST:PORT"))?;
        let addr: SocketAddr = addr
            .parse()
            .map_err(|e| format!("{s:?}: {e} (HOST must be an IP address)"))?;
        match scheme {
            "udp" => Ok(Self::Udp(addr)),
            "tcp" => Ok(Self::Tcp(addr)),
            _ => Err(format!("{s:?}: scheme must be udp or tcp")),
        }
    }
}

impl Listen {
    /// Binds the socket.
    pub fn bind(self) -> std::io::Result<Box<dyn Receiver>> {
        Ok(match self {
            Listen::Udp(a) => Box::new(UdpReceiver::bind(a)?),
            Listen::Tcp(a) => Box::new(TcpReceiver::bind(a)?),
        })
    }
}

/// Telegrams as UDP datagrams.
#[derive(Debug)]
pub struct UdpReceiver {
    socket: UdpSocket,
}

impl UdpReceiver {
    /// Binds `addr`.
    pub fn bind(addr: SocketAddr) -> std::io::Result<Self> {
        Ok(Self {
            socket: UdpSocket::bind(addr)?,
        })
    }
}

fn timed_out(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock
            | std::io::ErrorKind::TimedOut
            | std::io::ErrorKind::Interrupted
    )
}

impl Receiver for UdpReceiver {
    fn framing(&self) -> Framing {
        Framing::Datagram
    }
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<Chunk>> {
        self.socket
            .set_read_timeout(Some(timeout.max(Duration::from_millis(1))))?;
        let mut buf = [0u8; 2048];
        match self.socket.recv_from(&mut buf) {
            Ok((n, from)) => Ok(Some(Chunk {
                bytes: buf[..n].to_vec(),
                from: Some(from),
                t_rx_ns: None,
            })),
            Err(e) if timed_out(&e) => Ok(None),
            Err(e) => Err(e),
        }
    }
    fn local_addr(&self) -> Option<SocketAddr> {
        self.socket.local_addr().ok()
    }
}

/// Counters of a stream receiver's connections.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ConnectionStats {
    /// Connections accepted.
    pub accepted: u64,
    /// Connections dropped because a newer one arrived (a PLC that rebooted without closing).
    pub superseded: u64,
    /// Connections closed after [`TcpReceiver::idle_timeout`] without a byte.
    pub idle_closed: u64,
}

/// Telegrams over TCP: the PLC connects (TSEND_C as active partner) and streams.
///
/// One connection is served at a time, and it is always the newest: a PLC that reboots opens a
/// new connection while the old one may still look alive (no FIN was sent), and a client that
/// connects and stays silent must not block the PLC. A connection silent for longer than the
/// idle timeout is closed; TCP keepalive finds a peer that vanished.
#[derive(Debug)]
pub struct TcpReceiver {
    listener: TcpListener,
    conn: Option<(TcpStream, SocketAddr, Instant)>,
    idle_timeout: Duration,
    stats: ConnectionStats,
}

/// The default idle timeout: a hundred PLC cycles. A silent connection never blocks the PLC
/// (the newest connection is served): the timeout only frees a connection that went quiet,
/// and keepalive finds one whose peer vanished.
pub const TCP_IDLE_TIMEOUT: Duration = Duration::from_secs(10);

impl TcpReceiver {
    /// Listens on `addr`.
    pub fn bind(addr: SocketAddr) -> std::io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        Ok(Self {
            listener,
            conn: None,
            idle_timeout: TCP_IDLE_TIMEOUT,
            stats: ConnectionStats::default(),
        })
    }

    /// Sets how long a connection may stay silent before it is closed.
    pub fn with_idle_timeout(mut self, timeout: Duration) -> Self {
        self.idle_timeout = timeout;
        self
    }

    /// How long a connection may stay silent before it is closed.
    pub fn idle_timeout(&self) -> Duration {
        self.idle_timeout
    }

    /// Takes every connection waiting in the backlog; the newest is kept.
    fn accept_pending(&mut self) -> std::io::Result<()> {
        loop {
            match self.listener.accept() {
                Ok((s, from)) => {
                    s.set_nonblocking(false)?;
                    keepalive(&s);
                    self.stats.accepted += 1;
                    if let Some((_, old, _)) = self.conn.take() {
                        self.stats.superseded += 1;
                        tracing::warn!(%old, new = %from, "a newer PLC connection replaces the old one");
                    } else {
                        tracing::info!(%from, "PLC connected");
                    }
                    self.conn = Some((s, from, Instant::now()));
                }
                Err(e) if timed_out(&e) => return Ok(()),
                Err(e) => return Err(e),
            }
        }
    }
}

/// TCP keepalive after 1 s of silence, probing every second, given up after 3: a PLC that lost
/// power is noticed within about 4 s even where the idle timeout is long. Best effort: a socket
/// that refuses it still works.
fn keepalive(s: &TcpStream) {
    let k = socket2::TcpKeepalive::new()
        .with_time(Duration::from_secs(1))
        .with_interval(Duration::from_secs(1))
        .with_retries(3);
    if let Err(e) = socket2::SockRef::from(s).set_tcp_keepalive(&k) {
        tracing::debug!(error = %e, "TCP keepalive not set");
    }
}

impl Receiver for TcpReceiver {
    fn framing(&self) -> Framing {
        Framing::Stream
    }
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<Chunk>> {
        self.accept_pending()?;
        let idle_timeout = self.idle_timeout;
        let Some((stream, from, last)) = self.conn.as_mut() else {
            std::thread::sleep(timeout.min(Duration::from_millis(5)));
            return Ok(None);
        };
        // Short reads, so that a new connection waiting behind a silent one is taken soon.
        stream.set_read_timeout(Some(
            timeout.clamp(Duration::from_millis(1), Duration::from_millis(50)),
        ))?;
        let mut buf = [0u8; 4096];
        match stream.read(&mut buf) {
            Ok(0) => {
                tracing::info!(from = %from, "PLC disconnected");
                self.conn = None;
                Ok(None)
            }
            Ok(n) => {
                *last = Instant::now();
                Ok(Some(Chunk {
                    bytes: buf[..n].to_vec(),
                    from: Some(*from),
                    t_rx_ns: None,
                }))
            }
            Err(e) if timed_out(&e) => {
                if last.elapsed() > idle_timeout {
                    tracing::warn!(from = %from, "PLC connection silent: closed");
                    self.stats.idle_closed += 1;
                    self.conn = None;
                }
                Ok(None)
            }
            Err(e) => {
                tracing::warn!(error = %e, "PLC connection failed");
                self.conn = None;
                Ok(None)
            }
        }
    }
    fn local_addr(&self) -> Option<SocketAddr> {
        self.listener.local_addr().ok()
    }
    fn connections(&self) -> u64 {
        self.stats.accepted
    }
    fn connection_stats(&self) -> ConnectionStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_addresses_parse_with_clear_errors() {
        assert_eq!(
            "udp://127.0.0.1:30100".parse::<Listen>(),
            Ok(Listen::Udp("127.0.0.1:30100".parse().unwrap()))
        );
        assert!("tcp://[::1]:9".parse::<Listen>().is_ok());
        assert!("127.0.0.1:1"
            .parse::<Listen>()
            .unwrap_err()
            .contains("udp://"));
        assert!("http://127.0.0.1:1"
            .parse::<Listen>()
            .unwrap_err()
            .contains("scheme"));
        assert!("udp://plc:1"
            .parse::<Listen>()
            .unwrap_err()
            .contains("IP address"));
    }
}

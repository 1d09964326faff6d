//! Where telegrams come from: a UDP socket, a TCP listener the PLC connects to, or anything
//! else that yields received chunks (a replay of `raw/plc`).

use std::io::Read;
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, UdpSocket};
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
    /// Datagrams or connections refused because they came from an address not allowed.
    fn refused_sources(&self) -> u64 {
        0
    }
}

/// The addresses telegrams may come from: the PLC's. Empty: any address (a test, a bench).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AllowedSources(pub Vec<IpAddr>);

impl AllowedSources {
    /// Whether a datagram or connection from `from` is taken.
    pub fn allows(&self, from: &SocketAddr) -> bool {
        self.0.is_empty() || self.0.contains(&from.ip())
    }
}

/// Logs a refused source: the first, then every 100th.
fn refused(count: &mut u64, from: &SocketAddr) {
    *count += 1;
    if *count == 1 || (*count).is_multiple_of(100) {
        tracing::warn!(%from, refused = *count, "telegram source not allowed: refused");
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

impl std::fmt::Display for Listen {
    /// The form [`str::parse`] reads back: `udp://HOST:PORT` or `tcp://HOST:PORT`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Udp(a) => write!(f, "udp://{a}"),
            Self::Tcp(a) => write!(f, "tcp://{a}"),
        }
    }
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
    /// Binds the socket, taking telegrams from anyone.
    pub fn bind(self) -> std::io::Result<Box<dyn Receiver>> {
        self.bind_allowing(AllowedSources::default())
    }

    /// Binds the socket, taking telegrams only from `allowed`.
    pub fn bind_allowing(self, allowed: AllowedSources) -> std::io::Result<Box<dyn Receiver>> {
        Ok(match self {
            Listen::Udp(a) => Box::new(UdpReceiver::bind(a)?.allowing(allowed)),
            Listen::Tcp(a) => Box::new(TcpReceiver::bind(a)?.allowing(allowed)),
        })
    }
}

/// Telegrams as UDP datagrams.
#[derive(Debug)]
pub struct UdpReceiver {
    socket: UdpSocket,
    allowed: AllowedSources,
    refused: u64,
}

impl UdpReceiver {
    /// Binds `addr`.
    pub fn bind(addr: SocketAddr) -> std::io::Result<Self> {
        Ok(Self {
            socket: UdpSocket::bind(addr)?,
            allowed: AllowedSources::default(),
            refused: 0,
        })
    }

    /// Takes datagrams only from `allowed`.
    pub fn allowing(mut self, allowed: AllowedSources) -> Self {
        self.allowed = allowed;
        self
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
            Ok((_, from)) if !self.allowed.allows(&from) => {
                refused(&mut self.refused, &from);
                Ok(None)
            }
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
    fn refused_sources(&self) -> u64 {
        self.refused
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
    /// Connections refused (closed at once) because they came from an address not allowed.
    pub refused: u64,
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
    allowed: AllowedSources,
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
            allowed: AllowedSources::default(),
        })
    }

    /// Accepts connections only from `allowed`: any other is closed at once, and never
    /// replaces the PLC's connection.
    pub fn allowing(mut self, allowed: AllowedSources) -> Self {
        self.allowed = allowed;
        self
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
                Ok((s, from)) if !self.allowed.allows(&from) => {
                    drop(s);
                    refused(&mut self.stats.refused, &from);
                }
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
    fn refused_sources(&self) -> u64 {
        self.stats.refused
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

    /// Receives until a chunk comes or 200 polls pass.
    fn first_chunk(r: &mut dyn Receiver) -> Option<Chunk> {
        (0..200).find_map(|_| r.next(Duration::from_millis(10)).unwrap())
    }

    #[test]
    fn telegrams_from_addresses_not_allowed_are_refused() {
        let plc: IpAddr = "127.0.0.2".parse().unwrap();
        let allowed = AllowedSources(vec![plc]);
        // UDP: a datagram from 127.0.0.1 is refused, one from the PLC's address taken.
        let mut r = Listen::Udp("127.0.0.1:0".parse().unwrap())
            .bind_allowing(allowed.clone())
            .unwrap();
        let to = r.local_addr().unwrap();
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(b"not the PLC", to).unwrap();
        let the_plc = UdpSocket::bind("127.0.0.2:0").unwrap();
        the_plc.send_to(b"the PLC", to).unwrap();
        let c = first_chunk(r.as_mut()).unwrap();
        assert_eq!(c.bytes, b"the PLC");
        assert_eq!(c.from.unwrap().ip(), plc);
        assert_eq!(r.refused_sources(), 1);

        // TCP: the PLC's connection stays, a stranger's is closed and replaces nothing.
        let mut r = Listen::Tcp("127.0.0.1:0".parse().unwrap())
            .bind_allowing(allowed)
            .unwrap();
        let to = r.local_addr().unwrap();
        let connect_from = |ip: &str| {
            let s =
                socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::STREAM, None).unwrap();
            let from: SocketAddr = format!("{ip}:0").parse().unwrap();
            s.bind(&from.into()).unwrap();
            s.connect(&to.into()).unwrap();
            TcpStream::from(s)
        };
        let mut plc_conn = connect_from("127.0.0.2");
        std::io::Write::write_all(&mut plc_conn, b"first").unwrap();
        assert_eq!(first_chunk(r.as_mut()).unwrap().bytes, b"first");
        let mut stranger = connect_from("127.0.0.1");
        std::io::Write::write_all(&mut stranger, b"intruder").unwrap();
        std::io::Write::write_all(&mut plc_conn, b"second").unwrap();
        let c = first_chunk(r.as_mut()).unwrap();
        assert_eq!(c.bytes, b"second");
        assert_eq!(c.from.unwrap().ip(), plc);
        let stats = r.connection_stats();
        assert_eq!((stats.accepted, stats.refused, stats.superseded), (1, 1, 0));
    }
}

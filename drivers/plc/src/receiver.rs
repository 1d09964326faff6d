//! Where telegrams come from: a UDP socket, a TCP listener the PLC connects to, or anything
//! else that yields received chunks (a replay of `raw/plc`).

use std::io::Read;
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::Duration;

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

/// Telegrams over TCP: the PLC connects (TSEND_C as active partner) and streams; when the
/// connection drops, the next connection is accepted.
#[derive(Debug)]
pub struct TcpReceiver {
    listener: TcpListener,
    conn: Option<(TcpStream, SocketAddr)>,
    /// Connections accepted so far.
    pub connections: u64,
}

impl TcpReceiver {
    /// Listens on `addr`.
    pub fn bind(addr: SocketAddr) -> std::io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        Ok(Self {
            listener,
            conn: None,
            connections: 0,
        })
    }
}

impl Receiver for TcpReceiver {
    fn framing(&self) -> Framing {
        Framing::Stream
    }
    fn next(&mut self, timeout: Duration) -> std::io::Result<Option<Chunk>> {
        if self.conn.is_none() {
            match self.listener.accept() {
                Ok((s, from)) => {
                    s.set_nonblocking(false)?;
                    self.connections += 1;
                    tracing::info!(%from, "PLC connected");
                    self.conn = Some((s, from));
                }
                Err(e) if timed_out(&e) => {
                    std::thread::sleep(timeout.min(Duration::from_millis(5)));
                    return Ok(None);
                }
                Err(e) => return Err(e),
            }
        }
        let Some((stream, from)) = self.conn.as_mut() else {
            return Ok(None);
        };
        stream.set_read_timeout(Some(timeout.max(Duration::from_millis(1))))?;
        let mut buf = [0u8; 4096];
        match stream.read(&mut buf) {
            Ok(0) => {
                tracing::info!(from = %from, "PLC disconnected");
                self.conn = None;
                Ok(None)
            }
            Ok(n) => Ok(Some(Chunk {
                bytes: buf[..n].to_vec(),
                from: Some(*from),
                t_rx_ns: None,
            })),
            Err(e) if timed_out(&e) => Ok(None),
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
        self.connections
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

//! A minimal blocking Modbus TCP client for reading holding registers (function 03): what
//! `agvloc gateway read` and `agvloc bench gateway` poll the map with.

use std::io::{Read, Write};
use std::net::TcpStream;

/// Reads `count` holding registers at `addr` from unit `unit`, transaction `tid`. The outer
/// error is the link's; the inner `Err` is the server's exception code.
pub fn read_holding(
    s: &mut TcpStream,
    tid: u16,
    unit: u8,
    addr: u16,
    count: u16,
) -> std::io::Result<Result<Vec<u16>, u8>> {
    let mut req = Vec::with_capacity(12);
    req.extend_from_slice(&tid.to_be_bytes());
    req.extend_from_slice(&[0, 0, 0, 6, unit, 0x03]);
    req.extend_from_slice(&addr.to_be_bytes());
    req.extend_from_slice(&count.to_be_bytes());
    s.write_all(&req)?;
    let mut head = [0u8; 9];
    s.read_exact(&mut head)?;
    let bad = |what: String| std::io::Error::new(std::io::ErrorKind::InvalidData, what);
    if head[..2] != tid.to_be_bytes() {
        return Err(bad("reply to another transaction".to_owned()));
    }
    if head[7] & 0x80 != 0 {
        return Ok(Err(head[8]));
    }
    let n = usize::from(head[8]);
    if n != 2 * usize::from(count) {
        return Err(bad(format!("reply of {n} bytes for {count} registers")));
    }
    let mut data = vec![0u8; n];
    s.read_exact(&mut data)?;
    Ok(Ok(data
        .chunks_exact(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect()))
}

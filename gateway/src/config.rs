//! `gateway.toml`: where the gateway listens and what it allows. Every key is optional; an
//! unknown key, a wrong type or an absurd value is an error naming the file and the line.
//!
//! ```toml
//! bind = "0.0.0.0:502"
//! unit_ids = [1, 255]          # Siemens MB_CLIENT's MB_Unit_ID defaults to 255
//! stale_ms = 200               # no fusion/pose for this long: state 4 fault, "no pose"
//! word_order = "high_first"    # or "low_first", for the f32 block 18–23
//! writes_enabled = false       # the command block 100–108
//! write_allow = ["192.168.0.10"]  # client addresses allowed to write (the PLC)
//! max_clients = 16
//! idle_timeout_s = 60
//! max_requests_per_s = 100     # per connection; more are answered "server device busy"
//! calibrated = true            # register 2 bit 5: the system runs with calibration files
//! ```

use crate::map::WordOrder;
use agvloc_fusion::files::{parse_toml, FileError};
use std::net::{IpAddr, SocketAddr};

/// The gateway's settings.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GatewayConfig {
    /// Listening address.
    pub bind: SocketAddr,
    /// Unit ids answered (others get exception 0B).
    pub unit_ids: Vec<u8>,
    /// A pose older than this is not served as valid, ms.
    pub stale_ms: u64,
    /// Word order of the f32 block.
    pub word_order: WordOrder,
    /// Whether the command block may be written at all.
    pub writes_enabled: bool,
    /// Client addresses allowed to write.
    pub write_allow: Vec<IpAddr>,
    /// Connections served at once.
    pub max_clients: usize,
    /// A connection without a request for this long is closed, s.
    pub idle_timeout_s: f64,
    /// Requests per second one connection may make.
    pub max_requests_per_s: f64,
    /// Register 2 bit 5.
    pub calibrated: bool,
}

impl Default for GatewayConfig {
    fn default() -> Self {
        Self {
            bind: SocketAddr::from(([0, 0, 0, 0], 502)),
            unit_ids: vec![1, 255],
            stale_ms: 200,
            word_order: WordOrder::HighFirst,
            writes_enabled: false,
            write_allow: Vec::new(),
            max_clients: 16,
            idle_timeout_s: 60.0,
            max_requests_per_s: 100.0,
            calibrated: false,
        }
    }
}

impl GatewayConfig {
    /// Checks every value; `path` names the file in errors.
    pub fn validate(&self, path: &str) -> Result<(), FileError> {
        let bad = |message: String| FileError::Content {
            path: path.to_owned(),
            message,
        };
        if self.unit_ids.is_empty() {
            return Err(bad("unit_ids is empty: no request would be answered".into()));
        }
        if !(1..=60_000).contains(&self.stale_ms) {
            return Err(bad(format!("stale_ms = {}: 1 to 60000", self.stale_ms)));
        }
        if !(1..=1024).contains(&self.max_clients) {
            return Err(bad(format!(
                "max_clients = {}: 1 to 1024",
                self.max_clients
            )));
        }
        if !(self.idle_timeout_s.is_finite() && (0.1..=86_400.0).contains(&self.idle_timeout_s)) {
            return Err(bad(format!(
                "idle_timeout_s = {}: 0.1 to 86400",
                self.idle_timeout_s
            )));
        }
        if !(self.max_requests_per_s.is_finite()
            && (1.0..=100_000.0).contains(&self.max_requests_per_s))
        {
            return Err(bad(format!(
                "max_requests_per_s = {}: 1 to 100000",
                self.max_requests_per_s
            )));
        }
        if self.writes_enabled && self.write_allow.is_empty() {
            return Err(bad(
                "writes_enabled = true but write_allow is empty: name the PLC's address".into(),
            ));
        }
        Ok(())
    }
}

/// Parses a `gateway.toml`.
pub fn parse(text: &str, path: &str) -> Result<GatewayConfig, FileError> {
    let c: GatewayConfig = parse_toml(text, path)?;
    c.validate(path)?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_and_errors_with_file_and_line() {
        let c = parse("", "g.toml").unwrap();
        assert_eq!(c, GatewayConfig::default());
        let c = parse("bind = \"127.0.0.1:1502\"\nwrites_enabled = true\nwrite_allow = [\"127.0.0.1\"]\nword_order = \"low_first\"\n", "g.toml").unwrap();
        assert_eq!(c.word_order, WordOrder::LowFirst);
        assert!(c.writes_enabled);
        let e = parse("bind = \"127.0.0.1:1502\"\nstale = 3\n", "g.toml")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("g.toml:2"), "{e}");
        let e = parse("writes_enabled = true\n", "g.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("write_allow"), "{e}");
        let e = parse("idle_timeout_s = nan\n", "g.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("idle_timeout_s"), "{e}");
    }
}

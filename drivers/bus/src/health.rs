//! What the nodes' `health` reports say together (`agvloc status`): each node's latest state,
//! its rates from its last two reports, its errors, and whether it has gone quiet.

use crate::payload::{Health, MsgHeader, HEALTH_DEGRADED, HEALTH_FAULT, HEALTH_OK};
use serde::Serialize;
use std::collections::BTreeMap;

/// A node silent on `health` for longer than this is `stale`, ns (it reports once a second).
pub const STALE_NS: u64 = 3_000_000_000;

/// One node's status.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NodeStatus {
    /// The node's name.
    pub node: String,
    /// `ok`, `degraded`, `fault`, `stale` (no report for 3 s), or `unknown` (a status code this
    /// build does not know).
    pub state: &'static str,
    /// Seconds since its last report.
    pub age_s: f64,
    /// Messages taken in per second, between its last two reports (`None` from one report).
    pub in_rate_hz: Option<f64>,
    /// Messages published per second.
    pub out_rate_hz: Option<f64>,
    /// Messages taken in since it started.
    pub messages_in: u64,
    /// Messages published since it started.
    pub messages_out: u64,
    /// Errors since it started.
    pub errors: u64,
    /// Errors per second between its last two reports.
    pub error_rate_hz: Option<f64>,
    /// Code of its last error (0 none).
    pub last_error_code: u32,
}

/// A report and when it was published, host ns.
type Stamped = (u64, Health);

/// The reports seen, per node: the one before the last, and the last.
#[derive(Debug, Clone, Default)]
pub struct HealthBoard {
    nodes: BTreeMap<String, (Option<Stamped>, Stamped)>,
}

impl HealthBoard {
    /// An empty board.
    pub fn new() -> Self {
        Self::default()
    }

    /// A report, with its header (publish time on the host clock).
    pub fn observe(&mut self, header: &MsgHeader, report: &Health) {
        let t = header.t_publish_ns.max(header.t_event_ns);
        let name = report.node_name();
        match self.nodes.get_mut(&name) {
            Some((prev, last)) if t > last.0 => {
                *prev = Some(*last);
                *last = (t, *report);
            }
            Some(_) => {} // an older report (the topic's history): already superseded
            None => {
                self.nodes.insert(name, (None, (t, *report)));
            }
        }
    }

    /// Every node's status at host time `now_ns`, by name.
    pub fn status(&self, now_ns: u64) -> Vec<NodeStatus> {
        self.nodes
            .iter()
            .map(|(name, (prev, (t, h)))| {
                let age_ns = now_ns.saturating_sub(*t);
                let state = if age_ns > STALE_NS {
                    "stale"
                } else {
                    match h.status {
                        HEALTH_OK => "ok",
                        HEALTH_DEGRADED => "degraded",
                        HEALTH_FAULT => "fault",
                        _ => "unknown",
                    }
                };
                let rate = |f: fn(&Health) -> u64| {
                    prev.and_then(|(t0, h0)| {
                        let dt = t.saturating_sub(t0) as f64 * 1e-9;
                        (dt > 0.0).then(|| f(h).saturating_sub(f(&h0)) as f64 / dt)
                    })
                };
                NodeStatus {
                    node: name.clone(),
                    state,
                    age_s: age_ns as f64 * 1e-9,
                    in_rate_hz: rate(|h| h.messages_in),
                    out_rate_hz: rate(|h| h.messages_out),
                    messages_in: h.messages_in,
                    messages_out: h.messages_out,
                    errors: h.errors,
                    error_rate_hz: rate(|h| h.errors),
                    last_error_code: h.last_error_code,
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(node: &str, status: u32, n_in: u64, n_out: u64, errors: u64) -> Health {
        Health {
            status,
            messages_in: n_in,
            messages_out: n_out,
            errors,
            ..Health::named(node)
        }
    }

    fn at(t_s: f64) -> MsgHeader {
        MsgHeader {
            seq: 0,
            t_event_ns: (t_s * 1e9) as u64,
            t_publish_ns: (t_s * 1e9) as u64,
        }
    }

    #[test]
    fn rates_states_and_silence_per_node() {
        let mut b = HealthBoard::new();
        b.observe(&at(10.0), &report("camera", HEALTH_OK, 100, 100, 0));
        b.observe(&at(11.0), &report("camera", HEALTH_DEGRADED, 125, 124, 2));
        // A stale report from the history changes nothing.
        b.observe(&at(9.0), &report("camera", HEALTH_FAULT, 0, 0, 0));
        b.observe(&at(8.0), &report("imu", HEALTH_OK, 480, 480, 0));
        let s = b.status((11.5e9) as u64);
        assert_eq!(s.len(), 2);
        let cam = &s[0];
        assert_eq!((cam.node.as_str(), cam.state), ("camera", "degraded"));
        assert_eq!(cam.in_rate_hz, Some(25.0));
        assert_eq!(cam.out_rate_hz, Some(24.0));
        assert_eq!(cam.error_rate_hz, Some(2.0));
        assert!((cam.age_s - 0.5).abs() < 1e-9);
        let imu = &s[1];
        assert_eq!(imu.state, "stale", "silent for 3.5 s");
        assert_eq!(imu.in_rate_hz, None);
    }
}

//! `agvloc status`: every node's state, rates, counters and faults, from the `health` reports
//! on the bus (`agvloc_bus::health::HealthBoard`).

use super::{live_bus, print_json, Global};
use agvloc_bus::health::HealthBoard;
use agvloc_bus::topic::HealthTopic;
use serde_json::json;
use std::time::Duration;

/// Options of `agvloc status`.
#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// Listen this long for reports (nodes report once a second: two reports give rates).
    #[arg(long, default_value_t = 2.5, value_parser = listen_seconds)]
    listen_s: f64,
    /// Print one JSON object: `{"domain", "nodes": [{node, state, age_s, in_rate_hz, …}]}`.
    #[arg(long)]
    json: bool,
}

fn listen_seconds(s: &str) -> Result<f64, String> {
    super::args::positive_at_most(s, 60.0)
}

/// Runs `agvloc status`.
pub fn status(global: &Global, a: StatusArgs) -> anyhow::Result<()> {
    let bus = live_bus(global, "status")?;
    let sub = bus.subscriber::<HealthTopic>()?;
    let mut board = HealthBoard::new();
    let start = bus.clock().now_ns();
    let end = start + (a.listen_s * 1e9) as u64;
    while bus.clock().now_ns() < end && !super::stop_requested() {
        while let Some(m) = sub.receive()? {
            board.observe(&m.header, &m.payload);
        }
        bus.wait(Duration::from_millis(20));
    }
    let nodes = board.status(bus.clock().now_ns());
    if a.json {
        return print_json(&json!({"domain": global.domain, "nodes": nodes}));
    }
    if nodes.is_empty() {
        outln!(
            "no node reported on `health` in domain `{}` within {} s",
            global.domain,
            a.listen_s
        );
        return Ok(());
    }
    let rate = |r: Option<f64>| r.map_or("-".to_owned(), |v| format!("{v:.1}"));
    outln!(
        "{:<14} {:<9} {:>7} {:>9} {:>9} {:>8} {:>8}  last error",
        "node",
        "state",
        "age s",
        "in/s",
        "out/s",
        "errors",
        "err/s"
    );
    for n in &nodes {
        outln!(
            "{:<14} {:<9} {:>7.1} {:>9} {:>9} {:>8} {:>8}  {}",
            n.node,
            n.state,
            n.age_s,
            rate(n.in_rate_hz),
            rate(n.out_rate_hz),
            n.errors,
            rate(n.error_rate_hz),
            n.last_error_code
        );
    }
    Ok(())
}

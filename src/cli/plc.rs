//! `agvloc plc monitor`: receive the PLC's odometry telegrams, check them, show them; with
//! `--publish`, also the PLC driver node (`plc/wheels`, `odometry/twist`, `raw/plc`).

use super::{live_bus, print_json, Global};
use agvloc_bus::clock::MonotonicClock;
use agvloc_fusion::kinematics::{Geometry, OdometryConfig};
use agvloc_plc::receiver::{AllowedSources, Framing, Listen, Receiver};
use agvloc_plc::{geometry, Accepted};
use agvloc_protocols::plc_telegram::Limits;
use agvloc_runtime::drive_with;
use agvloc_runtime::nodes::plc::{PlcLink, PlcNode};
use agvloc_runtime::replay::PlcReplay;
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// The PLC odometry link.
#[derive(Debug, clap::Subcommand)]
pub enum PlcCommand {
    /// Receive telegrams, check every one, print the valid ones and count the rest.
    Monitor(MonitorArgs),
}

/// Options of `agvloc plc monitor`.
#[derive(Debug, clap::Args)]
pub struct MonitorArgs {
    /// Where to receive: udp://HOST:PORT (datagrams) or tcp://HOST:PORT (the PLC connects).
    #[arg(long, default_value = "udp://0.0.0.0:30100")]
    listen: Listen,
    /// Take telegrams only from these addresses (the PLC's), comma-separated or repeated;
    /// datagrams and connections from any other are refused and counted. Without it, any
    /// sender is taken (with a warning when listening beyond loopback).
    #[arg(long, value_delimiter = ',')]
    allow_source: Vec<std::net::IpAddr>,
    /// Instead of listening, feed the raw/plc traffic of a recording through the checks.
    #[arg(long, conflicts_with = "listen")]
    replay: Option<PathBuf>,
    /// Stop after this many valid telegrams.
    #[arg(long)]
    count: Option<u64>,
    /// Wheel positions (agv.toml); without it no twist is computed.
    #[arg(long)]
    geometry: Option<PathBuf>,
    /// Largest believable |steering angle|, degrees.
    #[arg(value_parser = super::args::positive_f32, long, default_value_t = 180.0)]
    max_steer_deg: f32,
    /// Largest believable |wheel speed|, m/s.
    #[arg(value_parser = super::args::positive_f32, long, default_value_t = 5.0)]
    max_speed_mps: f32,
    /// Publish plc/wheels, odometry/twist and raw/plc on the bus (the PLC driver node).
    #[arg(long)]
    publish: bool,
    /// Print one JSON object at the end.
    #[arg(long)]
    json: bool,
}

/// Runs a `plc` subcommand.
pub fn run(global: &Global, cmd: PlcCommand) -> anyhow::Result<()> {
    match cmd {
        PlcCommand::Monitor(a) => monitor(global, a),
    }
}

fn telegram_json(a: &Accepted, geometry: Option<&Geometry>) -> serde_json::Value {
    let t = &a.telegram;
    let twist = geometry.map(|g| {
        let tw = agvloc_plc::twist(t, g, &OdometryConfig::default());
        json!({
            "vx_mps": tw.vx_mps, "vy_mps": tw.vy_mps, "omega_dps": tw.omega_radps.to_degrees(),
            "residual_rms_mps": tw.residual_rms_mps, "flags": tw.flags,
        })
    });
    json!({
        "seq": t.seq, "plc_time_ms": t.plc_time_ms, "mode": t.mode, "status": t.status,
        "steer_deg": t.steer_deg, "speed_mps": t.speed_mps, "twist": twist,
        "t_event_ns": a.t_event_ns, "t_rx_ns": a.t_rx_ns,
    })
}

fn monitor(global: &Global, a: MonitorArgs) -> anyhow::Result<()> {
    let geometry = a.geometry.as_deref().map(geometry::load).transpose()?;
    let limits = Limits {
        max_steer_deg: a.max_steer_deg,
        max_speed_mps: a.max_speed_mps,
    };
    let receiver: Box<dyn Receiver> = match &a.replay {
        Some(path) => Box::new(PlcReplay::open(path)?),
        None => {
            let (Listen::Udp(at) | Listen::Tcp(at)) = a.listen;
            if a.allow_source.is_empty() && !at.ip().is_loopback() {
                tracing::warn!(
                    "listening on {at} for telegrams from any sender: give --allow-source with the PLC's address"
                );
            }
            a.listen
                .bind_allowing(AllowedSources(a.allow_source.clone()))
                .map_err(|e| anyhow::anyhow!("cannot listen on {:?}: {e}", a.listen))?
        }
    };
    // Always on stderr (also with --json): a caller that bound port 0 learns the port.
    eprintln!(
        "listening on {} ({})",
        receiver
            .local_addr()
            .map_or_else(|| "a recording".to_owned(), |x| x.to_string()),
        if receiver.framing() == Framing::Datagram {
            "udp"
        } else {
            "tcp"
        }
    );
    let link = PlcLink::new(receiver, limits, Arc::new(MonotonicClock));
    let mut listed = Vec::new();
    let mut show = |acc: &[Accepted], g: Option<&Geometry>| -> anyhow::Result<()> {
        for acc in acc {
            let j = telegram_json(acc, g);
            if a.json {
                listed.push(j);
            } else {
                outln!("{}", serde_json::to_string(&j)?);
            }
        }
        Ok(())
    };
    let link = if a.publish {
        // The PLC driver node, showing what it publishes.
        let bus = live_bus(global, "plc")?;
        let mut node = PlcNode::new(&bus, link, geometry, a.count)?;
        drive_with(&mut node, &bus, &super::stop_requested, |n| {
            show(n.link().accepted(), n.geometry()).map(|()| true)
        })?;
        node.into_link()
    } else {
        let mut link = link;
        while a.count.is_none_or(|c| link.decoder().accepted() < c)
            && !super::stop_requested()
            && !link.receiver().ended()
        {
            if link.poll(Duration::from_millis(100))?.is_some() {
                show(link.accepted(), geometry.as_ref())?;
            }
        }
        link
    };
    let decoder = link.decoder();
    let e = decoder.errors();
    let errors = json!({
        "crc": e.crc, "magic": e.magic, "length": e.length, "range": e.range,
        "lost": e.lost, "duplicate": e.duplicate, "reordered": e.reordered,
        "version": e.version, "restarts": e.restarts, "skipped_bytes": decoder.skipped_bytes(),
        "backlog": e.backlog, "clock_frozen": e.clock_frozen, "clock_drift": e.clock_drift,
    });
    let connections = link.receiver().connection_stats();
    if a.json {
        print_json(&json!({
            "telegrams": listed, "errors": errors, "connections": connections,
            "refused_sources": link.receiver().refused_sources(),
            "clock_fault": decoder.clock_fault(),
        }))
    } else {
        eprintln!("{} valid telegrams; errors {errors}", decoder.accepted());
        Ok(())
    }
}

//! `agvloc plc monitor`: receive the PLC's odometry telegrams, check them, show them; with
//! `--publish`, also the PLC driver node (`plc/wheels`, `odometry/twist`, `raw/plc`).

use super::{live_bus, print_json, Global};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{RawHeader, DIRECTION_RX};
use agvloc_bus::topic::{OdometryTwistTopic, PlcWheelsTopic, RawPlcTopic};
use agvloc_fusion::kinematics::{Geometry, OdometryConfig};
use agvloc_mocks::replay::{RawReplay, PLC_LINK_TCP, PLC_LINK_UDP};
use agvloc_plc::receiver::{AllowedSources, Chunk, Framing, Listen, Receiver};
use agvloc_plc::{geometry, Accepted, PlcDecoder};
use agvloc_protocols::plc_telegram::Limits;
use serde_json::json;
use std::path::PathBuf;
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
    let mut receiver: Box<dyn Receiver> = match &a.replay {
        Some(path) => Box::new(ReplayReceiver::open(path)?),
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
    {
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
    }
    let bus = if a.publish {
        Some(live_bus(global, "plc")?)
    } else {
        None
    };
    let mut pubs = match &bus {
        Some(b) => Some((
            b.publisher::<PlcWheelsTopic>()?,
            b.publisher::<OdometryTwistTopic>()?,
            b.slice_publisher::<RawPlcTopic>(8192)?,
        )),
        None => None,
    };
    let mut health = bus
        .as_ref()
        .map(|b| super::HealthReporter::new(b, "plc"))
        .transpose()?;
    let clock = MonotonicClock;
    let mut decoder = PlcDecoder::new(limits);
    let mut connections = 0;
    let mut listed = Vec::new();
    let mut accepted = Vec::new();
    while a.count.is_none_or(|c| decoder.accepted() < c)
        && !super::stop_requested()
        && !receiver.ended()
    {
        let next = receiver.next(Duration::from_millis(100))?;
        if let Some(h) = health.as_mut() {
            let e = decoder.errors();
            let errors = e.crc
                + e.magic
                + e.length
                + e.version
                + e.range
                + e.lost
                + e.duplicate
                + e.clock_frozen
                + e.clock_drift;
            // A PLC clock that is stopped or drifting is a fault of the link.
            h.tick(
                clock.now_ns(),
                decoder.clock_fault().is_none(),
                decoder.accepted(),
                decoder.accepted(),
                errors,
            )?;
        }
        let Some(chunk) = next else {
            continue;
        };
        if receiver.connections() != connections {
            connections = receiver.connections();
            decoder.new_connection();
        }
        let t_rx = chunk.t_rx_ns.unwrap_or_else(|| clock.now_ns());
        accepted.clear();
        match receiver.framing() {
            Framing::Datagram => accepted.extend(decoder.datagram(&chunk.bytes, t_rx)),
            Framing::Stream => decoder.stream(&chunk.bytes, t_rx, &mut accepted),
        }
        if let Some((wheels, twist, raw)) = pubs.as_mut() {
            let header = RawHeader {
                msg: agvloc_bus::payload::MsgHeader {
                    t_event_ns: t_rx,
                    ..Default::default()
                },
                direction: DIRECTION_RX,
                link: match receiver.framing() {
                    Framing::Datagram => PLC_LINK_UDP,
                    Framing::Stream => PLC_LINK_TCP,
                },
            };
            raw.publish(header, &chunk.bytes)?;
            for acc in &accepted {
                wheels.publish(acc.t_event_ns, &agvloc_plc::wheels(&acc.telegram))?;
                if let Some(g) = &geometry {
                    let tw = agvloc_plc::twist(&acc.telegram, g, &OdometryConfig::default());
                    twist.publish(acc.t_event_ns, &tw)?;
                }
            }
        }
        for acc in &accepted {
            let j = telegram_json(acc, geometry.as_ref());
            if a.json {
                listed.push(j);
            } else {
                outln!("{}", serde_json::to_string(&j)?);
            }
        }
    }
    let e = decoder.errors();
    let errors = json!({
        "crc": e.crc, "magic": e.magic, "length": e.length, "range": e.range,
        "lost": e.lost, "duplicate": e.duplicate, "reordered": e.reordered,
        "version": e.version, "restarts": e.restarts, "skipped_bytes": decoder.skipped_bytes(),
        "backlog": e.backlog, "clock_frozen": e.clock_frozen, "clock_drift": e.clock_drift,
    });
    let connections = receiver.connection_stats();
    if a.json {
        print_json(&json!({
            "telegrams": listed, "errors": errors, "connections": connections,
            "refused_sources": receiver.refused_sources(),
            "clock_fault": decoder.clock_fault(),
        }))
    } else {
        eprintln!("{} valid telegrams; errors {errors}", decoder.accepted());
        Ok(())
    }
}

/// The received chunks of a recording's `raw/plc`, framed as they were recorded.
struct ReplayReceiver {
    replay: RawReplay,
    framing: Framing,
    first: Option<agvloc_mocks::replay::RawChunk>,
    ended: bool,
}

impl ReplayReceiver {
    fn open(path: &std::path::Path) -> anyhow::Result<Self> {
        let mut replay =
            RawReplay::open(path, <RawPlcTopic as agvloc_bus::topic::SliceTopic>::NAME)?;
        let first = replay.next_chunk().transpose()?;
        let framing = match first.as_ref().map(|c| c.link) {
            Some(PLC_LINK_TCP) => Framing::Stream,
            _ => Framing::Datagram,
        };
        Ok(Self {
            ended: first.is_none(),
            replay,
            framing,
            first,
        })
    }
}

impl Receiver for ReplayReceiver {
    fn framing(&self) -> Framing {
        self.framing
    }
    fn next(&mut self, _timeout: Duration) -> std::io::Result<Option<Chunk>> {
        let next = match self.first.take() {
            Some(c) => Some(c),
            None => self
                .replay
                .next_chunk()
                .transpose()
                .map_err(|e| std::io::Error::other(e.to_string()))?,
        };
        match next {
            Some(c) => Ok(Some(Chunk {
                bytes: c.bytes,
                from: None,
                t_rx_ns: Some(c.t_ns),
            })),
            None => {
                self.ended = true;
                Ok(None)
            }
        }
    }
    fn local_addr(&self) -> Option<std::net::SocketAddr> {
        None
    }
    fn ended(&self) -> bool {
        self.ended
    }
}

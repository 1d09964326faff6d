//! `agvloc gateway serve` (the Modbus TCP gateway to the PLC) and `agvloc gateway read` (a
//! diagnostic client that decodes register map v1). See docs/gateway.md.

use super::{live_bus, print_json, Global};
use agvloc_gateway::map::{decode_pose_block, WordOrder, POSE_BLOCK_LEN};
use agvloc_gateway::GatewayConfig;
use agvloc_runtime::drive_with;
use agvloc_runtime::nodes::gateway::GatewayNode;
use anyhow::Context;
use serde_json::json;
use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::time::Duration;

/// The field-bus gateway.
#[derive(Debug, clap::Subcommand)]
pub enum GatewayCommand {
    /// Serve register map v1 over Modbus TCP from `fusion/pose` and `health`.
    Serve(ServeArgs),
    /// Read and decode registers 0–23 of a gateway (or of any server of map v1).
    Read(ReadArgs),
}

/// Options of `agvloc gateway serve`.
#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Listening address (overrides `bind` of the configuration; default 0.0.0.0:502).
    #[arg(long)]
    bind: Option<SocketAddr>,
    /// gateway.toml (docs/gateway.md); without it, the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the gateway's counters as one JSON line a second on stdout.
    #[arg(long)]
    json_status: bool,
}

/// Options of `agvloc gateway read`.
#[derive(Debug, clap::Args)]
pub struct ReadArgs {
    /// The gateway, HOST:PORT.
    #[arg(long)]
    connect: SocketAddr,
    /// Modbus unit id.
    #[arg(long, default_value_t = 1)]
    unit: u8,
    /// Word order of the f32 block (as the gateway is configured).
    #[arg(long, value_enum, default_value = "high-first")]
    word_order: WordOrderArg,
    /// Read ten times a second until Ctrl-C, a line each.
    #[arg(long)]
    watch: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `--word-order`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum WordOrderArg {
    /// High word first (Siemens).
    HighFirst,
    /// Low word first.
    LowFirst,
}

/// Runs a `gateway` subcommand.
pub fn run(global: &Global, cmd: GatewayCommand) -> anyhow::Result<()> {
    match cmd {
        GatewayCommand::Serve(a) => serve(global, a),
        GatewayCommand::Read(a) => read(a),
    }
}

fn serve(global: &Global, a: ServeArgs) -> anyhow::Result<()> {
    let mut config = match &a.config {
        Some(p) => {
            let text = agvloc_fusion::files::read(p)?;
            agvloc_gateway::config::parse(&text, &p.display().to_string())?
        }
        None => GatewayConfig::default(),
    };
    if let Some(b) = a.bind {
        config.bind = b;
    }
    let bus = live_bus(global, "gateway")?;
    let mut node = GatewayNode::new(&bus, config)?;
    // Always on stderr: a caller that bound port 0 learns the port.
    eprintln!("serving Modbus TCP on {}", node.local_addr());
    let clock = bus.clock().clone();
    let mut last_status = clock.now_ns();
    drive_with(&mut node, &bus, &super::stop_requested, |node| {
        let now = clock.now_ns();
        if a.json_status && now.saturating_sub(last_status) >= 1_000_000_000 {
            last_status = now;
            let j = json!({"stats": node.shared().stats.snapshot()});
            // A reader that went away ends the status, and the gateway with it.
            return Ok(writeln!(std::io::stdout(), "{j}").is_ok());
        }
        Ok(true)
    })?;
    Ok(())
}

fn read(a: ReadArgs) -> anyhow::Result<()> {
    let order = match a.word_order {
        WordOrderArg::HighFirst => WordOrder::HighFirst,
        WordOrderArg::LowFirst => WordOrder::LowFirst,
    };
    let mut s = TcpStream::connect_timeout(&a.connect, Duration::from_secs(3))
        .with_context(|| format!("cannot connect to {}", a.connect))?;
    s.set_read_timeout(Some(Duration::from_secs(3)))?;
    let mut tid = 0u16;
    loop {
        tid = tid.wrapping_add(1);
        let regs = agvloc_gateway::client::read_holding(&mut s, tid, a.unit, 0, POSE_BLOCK_LEN)
            .with_context(|| format!("reading {}", a.connect))?
            .map_err(|code| anyhow::anyhow!("{}: exception {code:#04x}", a.connect))?;
        let mut r = [0u16; POSE_BLOCK_LEN as usize];
        r.copy_from_slice(&regs);
        let d = decode_pose_block(&r, order);
        if a.json {
            print_json(&json!({"registers": regs, "decoded": d}))?;
        } else {
            outln!(
                "{:<14} valid {} hb {:>5}  x {:>11.2} mm  y {:>11.2} mm  yaw {:>9.4}°  σ {:.2}/{:.2} mm  age {} ms  leds {}  fault {}",
                d.state_name,
                u8::from(d.pose_valid),
                d.heartbeat,
                d.x_mm,
                d.y_mm,
                d.yaw_deg,
                d.sigma_x_mm,
                d.sigma_y_mm,
                d.age_of_last_fix_ms,
                d.leds_used,
                d.fault_code
            );
        }
        if !a.watch || super::stop_requested() {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

//! `agvloc run --config agvloc.toml`: the whole system as one supervised daemon
//! (docs/deployment.md). Every node of the file runs as a thread of this process, or with
//! `--split` as a process of its own on the same bus; the supervisor restarts a node that
//! fails and reports what happened on `health`. Under systemd (`Type=notify`) it says ready
//! once every node is up, and pings the watchdog only while poses are being produced.

use super::{domain_given, print_json, stop_requested, Global};
use agvloc_runtime::claim::ClaimInfo;
use agvloc_runtime::config::{self, NodeSpec, Plan};
use agvloc_runtime::supervisor::{NodeState, Supervisor, Tick, Worker};
use agvloc_runtime::Ended;
use anyhow::Context;
use serde_json::json;
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The bus domain of a replayed incident, unless --domain names another: never the
/// production one.
pub const REPLAY_DOMAIN: &str = "agvloc-replay";

/// Options of `agvloc run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The system's configuration (docs/deployment.md).
    #[arg(long)]
    config: PathBuf,
    /// Run every node as a process of its own (on the same bus), not as a thread.
    #[arg(long)]
    split: bool,
    /// Check the configuration and every file it names, print what would run, and exit.
    #[arg(long)]
    check: bool,
    /// Replay an incident: the device topics of this recording (a black-box segment, an
    /// `agvloc record` file; or a folder: its recordings one after the other, the black box's
    /// ring) in place of the devices, through the configured vision, fusion and gateway; the
    /// daemon ends with the recording. Bus domain `agvloc-replay` unless --domain names another.
    #[arg(long, value_name = "FILE.mcap|DIR")]
    replay: Option<PathBuf>,
    /// The replay's speed (1 real time, 2 twice as fast).
    #[arg(long, default_value_t = 1.0, value_parser = super::args::positive_f64, requires = "replay")]
    speed: f64,
    /// Where the replay's gateway serves (never the configured address: a replay must not
    /// reach the PLC); port 0 picks a free one, logged at start.
    #[arg(long, default_value = "127.0.0.1:0", requires = "replay")]
    gateway_bind: std::net::SocketAddr,
    /// Internal (`--split`): run only this node, unsupervised.
    #[arg(long, hide = true)]
    node: Option<String>,
    /// Print one JSON object: the plan with --check, the nodes' reports at the end.
    #[arg(long)]
    json: bool,
}

fn describe(spec: &NodeSpec) -> serde_json::Value {
    match spec {
        NodeSpec::Platform(s, track) => json!({
            "chain": s.chain, "source": s.source.path(), "address": s.head.address,
            "tracking": track.is_some(),
            "handover": track.as_ref().is_some_and(|t| t.aim.is_some()),
            "gives_way_to": track.as_ref().and_then(|t| t.aim.as_ref()).and_then(|a| a.give_way_to),
        }),
        NodeSpec::Imu(src, s) => {
            json!({"source": src.path(), "rate_hz": s.rate_hz, "configure": s.configure})
        }
        NodeSpec::Plc(s) => json!({
            "listen": format!("{:?}", s.listen), "allow_source": s.allowed.0,
            "twist": s.geometry.is_some(),
        }),
        NodeSpec::Camera(s) => json!({
            "chain": s.chain, "device": format!("{:?}", s.spec), "exposure_control": s.node.exposure.is_some(),
            "follow_window": s.node.window,
        }),
        NodeSpec::Vision(v) => json!({
            "chain": v.chain, "camera_id": v.chain.camera_id(),
            "camera_px": [v.camera.width, v.camera.height],
            "targets": v.targets.iter().map(|(id, t)| json!({"id": id, "name": t.name, "leds": t.leds.len()})).collect::<Vec<_>>(),
        }),
        NodeSpec::Fusion(c, _) => json!({
            "output_period_ms": c.output_period_ns as f64 * 1e-6,
            "cameras": if c.back.is_some() { 2 } else { 1 },
        }),
        NodeSpec::Gateway(g) => json!({"bind": g.bind, "writes_enabled": g.writes_enabled}),
        NodeSpec::Replay(r) => json!({"file": r.file, "speed": r.speed, "waits_for": r.consumers}),
        NodeSpec::BlackBox(b) => json!({
            "dir": b.dir, "max_total_mib": b.max_total_mib, "frame_every": b.frame_every,
        }),
    }
}

/// Runs `agvloc run`.
pub fn run(global: &Global, a: RunArgs) -> anyhow::Result<()> {
    let mut plan: Plan = config::load(&a.config)?;
    if let Some(file) = &a.replay {
        // Readable before anything starts (a folder: its first recording).
        let files = agvloc_runtime::nodes::replay::recordings(file)?;
        let first = files
            .front()
            .with_context(|| format!("{}: no recording (*.mcap) in it", file.display()))?;
        agvloc_record::Reader::open(first)?;
        // A free port chosen here, so that it can be said (and handed to --split's nodes).
        let bind = if a.gateway_bind.port() == 0 {
            std::net::TcpListener::bind(a.gateway_bind)
                .and_then(|l| l.local_addr())
                .with_context(|| format!("no free port on {}", a.gateway_bind.ip()))?
        } else {
            a.gateway_bind
        };
        if plan.nodes.iter().any(|(n, _)| *n == "gateway") {
            tracing::warn!(
                "replay: the gateway serves on {bind} (the PLC's address is left alone)"
            );
        }
        plan = plan.replaying(file, a.speed, bind);
        plan.domain = REPLAY_DOMAIN.to_owned();
    }
    if domain_given() {
        plan.domain = global.domain.clone();
    }
    if a.check {
        let nodes: Vec<_> = plan
            .nodes
            .iter()
            .map(|(n, s)| json!({"node": n, "settings": describe(s)}))
            .collect();
        if a.json {
            return print_json(&json!({
                "config": a.config, "domain": plan.domain, "supervision": plan.policy, "nodes": nodes,
            }));
        }
        outln!(
            "{}: valid; bus domain `{}`; restart {:?}, at most {} in {} s",
            a.config.display(),
            plan.domain,
            plan.policy.restart,
            plan.policy.max_restarts,
            plan.policy.window_s
        );
        for n in nodes {
            outln!(
                "  {:<13} {}",
                n["node"].as_str().unwrap_or(""),
                n["settings"]
            );
        }
        return Ok(());
    }
    if let Some(name) = &a.node {
        let _log = forward_log(&plan.domain, name);
        let result = run_one(&plan, name);
        if let Err(e) = &result {
            // Its supervisor says that it ended; this says why, on the bus too.
            tracing::error!("node {name}: {e:#}");
        }
        return result;
    }
    // One daemon per domain; simulated sources see the production one (docs/deployment.md).
    let _claim = agvloc_runtime::claim::claim(&ClaimInfo {
        pid: std::process::id(),
        domain: plan.domain.clone(),
        plc_listen: plan.nodes.iter().find_map(|(_, s)| match s {
            NodeSpec::Plc(p) => Some(p.listen.to_string()),
            _ => None,
        }),
        gateway_bind: plan.nodes.iter().find_map(|(_, s)| match s {
            NodeSpec::Gateway(g) => Some(g.bind.to_string()),
            _ => None,
        }),
    })?;
    let _log = forward_log(&plan.domain, agvloc_runtime::supervisor::SUPERVISOR_NODE);
    let mut supervisor = Supervisor::new(&plan.domain, plan.policy);
    let exe = std::env::current_exe().context("cannot find this program to start its nodes")?;
    for (name, spec) in &plan.nodes {
        let worker = if a.split {
            let mut args = vec![
                "run".to_owned(),
                "--config".to_owned(),
                a.config.display().to_string(),
                "--node".to_owned(),
                (*name).to_owned(),
                "--domain".to_owned(),
                plan.domain.clone(),
            ];
            if let Some(f) = &a.replay {
                args.extend([
                    "--replay".to_owned(),
                    f.display().to_string(),
                    "--speed".to_owned(),
                    a.speed.to_string(),
                    "--gateway-bind".to_owned(),
                    plan.nodes
                        .iter()
                        .find_map(|(_, s)| match s {
                            NodeSpec::Gateway(g) => Some(g.bind.to_string()),
                            _ => None,
                        })
                        .unwrap_or_else(|| a.gateway_bind.to_string()),
                ]);
            }
            for _ in 0..global.verbose {
                args.push("-v".to_owned());
            }
            Worker::Process(exe.clone(), args)
        } else {
            Worker::Thread(spec.factory())
        };
        // Every node's fault is the system's, but the black box's (a full disk must not stop
        // the AGV) and the back camera chain's (a second camera is redundancy: the front one
        // and the odometry carry the pose without it); their own `health` says so.
        let critical = !matches!(
            *name,
            "blackbox" | "back-camera" | "back-platform" | "back-vision"
        );
        supervisor.add(name, worker, critical);
    }
    tracing::warn!(
        "agvloc run: {} nodes ({}) on bus domain `{}`",
        plan.nodes.len(),
        if a.split { "processes" } else { "threads" },
        plan.domain
    );
    let has_fusion = plan.nodes.iter().any(|(n, _)| *n == "fusion");
    let mut notify = Notifier::new();
    // A replay ends the daemon a second after the recording's end (the nodes' last outputs).
    let replay_done = std::cell::Cell::new(None::<Instant>);
    let stop = || {
        stop_requested()
            || replay_done
                .get()
                .is_some_and(|t| t.elapsed().as_secs() >= 1)
    };
    let reports = supervisor.run(&stop, &mut |t: &Tick| {
        notify.tick(t, has_fusion);
        // A replay that fails is over too (restarting it would feed the nodes the recording
        // twice): the daemon ends, and its report says why.
        let over = t.nodes.iter().any(|n| {
            n.node == "replay"
                && !matches!(n.state, NodeState::Running { .. } | NodeState::Starting)
        });
        if over && replay_done.get().is_none() {
            tracing::warn!("agvloc run: the replay has ended");
            replay_done.set(Some(Instant::now()));
        }
    })?;
    let _ = notify_systemd(&[sd_notify::NotifyState::Stopping]);
    if a.json {
        print_json(&json!({"nodes": reports}))?;
    }
    Ok(())
}

/// The process's log lines onto the bus's `log` until dropped; the lines of no node are
/// `node`'s. A diagnostic: when it cannot start, the journal says so and the nodes run on.
fn forward_log(domain: &str, node: &str) -> Option<agvloc_runtime::buslog::LogForwarder> {
    let started = agvloc_runtime::buslog::LogForwarder::start(
        &agvloc_runtime::buslog::LOG_SINK,
        domain,
        node,
        std::sync::Arc::new(agvloc_bus::clock::MonotonicClock),
    );
    match started {
        Ok(f) => Some(f),
        Err(e) => {
            tracing::error!("{e:#}; the log lines are in the journal only");
            None
        }
    }
}

/// `--node NAME`: one node in this process, unsupervised (its supervisor is the parent).
fn run_one(plan: &Plan, name: &str) -> anyhow::Result<()> {
    let Some((_, spec)) = plan.nodes.iter().find(|(n, _)| *n == name) else {
        anyhow::bail!("the configuration has no node `{name}`");
    };
    let clock: std::sync::Arc<dyn agvloc_bus::clock::Clock> =
        std::sync::Arc::new(agvloc_bus::clock::MonotonicClock);
    let bus = agvloc_bus::Bus::open(&plan.domain, name, clock)?;
    let mut node = (spec.factory())(&bus)?;
    match agvloc_runtime::drive(node.as_mut(), &bus, &stop_requested)? {
        Ended::Done | Ended::Stopped => Ok(()),
    }
}

/// Sends systemd `states` (nothing without `NOTIFY_SOCKET`), never waiting: a service manager
/// whose queue is full (it is not reading; a unix datagram queue holds 10 by default) gets
/// `WouldBlock`, not a daemon stuck in `send` — its supervisor loop and its stop must go on.
/// `sd_notify::notify` sends blocking; this is the same message, non-blocking.
fn notify_systemd(states: &[sd_notify::NotifyState]) -> std::io::Result<()> {
    use std::fmt::Write as _;
    use std::os::unix::ffi::OsStrExt;
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return Ok(());
    };
    let mut msg = String::new();
    for s in states {
        let _ = writeln!(msg, "{s}");
    }
    let sock = std::os::unix::net::UnixDatagram::unbound()?;
    match path.as_bytes().strip_prefix(b"@") {
        Some(name) => {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
            sock.connect_addr(&addr)?;
        }
        None => sock.connect(&path)?,
    }
    sock.set_nonblocking(true)?;
    let sent = sock.send(msg.as_bytes())?;
    if sent == msg.len() {
        Ok(())
    } else {
        Err(std::io::Error::new(
            std::io::ErrorKind::WriteZero,
            "incomplete notification",
        ))
    }
}

/// Talks to systemd (nothing without `NOTIFY_SOCKET`).
struct Notifier {
    ready: bool,
    said_ready: bool,
    watchdog: Option<Duration>,
    last_ping: Instant,
    last_status: Instant,
    last_text: String,
}

impl Notifier {
    fn new() -> Self {
        // Pinged at half the interval systemd asks for.
        let watchdog =
            sd_notify::watchdog_enabled().map(|d| (d / 2).max(Duration::from_millis(100)));
        Self {
            ready: false,
            said_ready: false,
            watchdog,
            last_ping: Instant::now(),
            last_status: Instant::now(),
            last_text: String::new(),
        }
    }

    fn tick(&mut self, t: &Tick, has_fusion: bool) {
        let running = t
            .nodes
            .iter()
            .filter(|n| matches!(n.state, NodeState::Running { .. }))
            .count();
        let troubled: Vec<String> = t
            .nodes
            .iter()
            .filter_map(|n| match &n.state {
                NodeState::Restarting { reason, fault, .. } => Some(format!(
                    "{} {} ({reason})",
                    n.node,
                    if *fault { "in fault" } else { "restarting" }
                )),
                NodeState::GaveUp { reason } => Some(format!("{} gave up ({reason})", n.node)),
                _ => None,
            })
            .collect();
        let text = format!(
            "{running}/{} nodes running{}{}",
            t.nodes.len(),
            if t.fault { "; FAULT" } else { "" },
            if troubled.is_empty() {
                String::new()
            } else {
                format!("; {}", troubled.join("; "))
            }
        );
        // Ready once every node's first start is decided: it runs, or it failed and is being
        // retried (an IMU unplugged at boot must not keep the service "starting" until systemd
        // kills it; the status line and `health` say what is missing).
        if !self.ready && t.all_tried {
            if !self.said_ready {
                self.said_ready = true;
                if t.all_up {
                    tracing::warn!("agvloc run: every node is up");
                } else {
                    tracing::warn!("agvloc run: started; not every node is up: {text}");
                }
            }
            // Sent until it goes: a service manager that is not reading (its queue full) gets
            // it at a later tick. Any other failure (no such socket) is said once, not retried.
            match notify_systemd(&[
                sd_notify::NotifyState::Ready,
                sd_notify::NotifyState::Status(&text),
            ]) {
                Ok(()) => self.ready = true,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => {
                    self.ready = true;
                    tracing::error!("agvloc run: cannot tell the service manager it is ready: {e}");
                }
            }
        }
        if text != self.last_text || self.last_status.elapsed() > Duration::from_secs(10) {
            if text != self.last_text {
                tracing::info!("agvloc run: {text}");
            }
            let _ = notify_systemd(&[sd_notify::NotifyState::Status(&text)]);
            self.last_text = text;
            self.last_status = Instant::now();
        }
        // The watchdog is fed only while the pipeline works: poses flowing, or the fusion node
        // alive (its own health within 3 s) while it has no fix (after a boot, a filter reset).
        // A daemon whose loop or fusion is stuck stops the pings and is restarted by systemd;
        // a node in fault is the supervisor's to report (the poses say `fault`).
        let healthy = !has_fusion || t.poses_flowing || t.fusion_alive;
        if let Some(every) = self.watchdog {
            // A ping that did not go (a full queue) is tried again at the next tick, not half a
            // watchdog interval later: one lost ping must not get a working daemon restarted.
            if healthy
                && self.last_ping.elapsed() >= every
                && notify_systemd(&[sd_notify::NotifyState::Watchdog]).is_ok()
            {
                self.last_ping = Instant::now();
            }
        }
    }
}

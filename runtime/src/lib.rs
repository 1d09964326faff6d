//! agvloc's nodes as library code, and the daemon that runs them (docs/deployment.md).
//!
//! Every node has one lifecycle, the shape of copper-rs's tasks: it is **created** from its
//! settings (opening its bus ports and its device), **stepped** — each step takes what has
//! arrived, processes it on message time, publishes, and says whether there is more to do —
//! with the host time passed in, and **finished** (flush, release the device). The CLI's node
//! commands (`agvloc fusion`, `agvloc vision`, `plc monitor --publish`, …) and `agvloc run`
//! drive the same nodes through [`drive`]; tests reach them directly.
//!
//! [`supervisor`] restarts a node that fails under a stated [`supervisor::RestartPolicy`];
//! [`config`] is `agvloc.toml`, validated completely before anything starts.

pub mod buslog;
pub mod claim;
pub mod config;
pub mod convert;
pub mod nodes;
pub mod replay;
pub mod supervisor;

use agvloc_bus::payload::{Health, HEALTH_DEGRADED, HEALTH_FAULT, HEALTH_OK};
use agvloc_bus::topic::HealthTopic;
use agvloc_bus::{ipc, Bus, Publisher};
use std::time::Duration;

/// What a step did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Something was processed: step again at once.
    Busy,
    /// Nothing had arrived (the node waited briefly inside the step).
    Idle,
    /// Nothing to do before this long (a device being reopened).
    Wait(Duration),
    /// The source has ended (a recording, a `--count`): the node is done.
    Ended,
}

/// A node's counters, as `health` carries them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Whether its device (or its input) is there: `false` reports `fault`.
    pub connected: bool,
    /// Messages taken in since it was created.
    pub messages_in: u64,
    /// Messages published since it was created.
    pub messages_out: u64,
    /// Errors counted since it was created.
    pub errors: u64,
    /// Code of the last error, 0 none (docs/deployment.md lists them).
    pub last_error_code: u32,
}

/// A node: created from its settings, stepped with the host time passed in, finished.
pub trait Node {
    /// Its name on `health` (`fusion`, `vision`, `camera`, `platform`, `imu`, `plc`, `gateway`).
    fn name(&self) -> &'static str;
    /// One step at host time `now_ns`.
    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step>;
    /// Its counters now.
    fn counters(&self) -> Counters;
    /// Flushes what it holds and releases its device; called once, after the last step.
    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        Ok(())
    }
}

/// Publishes a node's `health` once a second: `ok`, `degraded` while errors grow, `fault` when
/// its device is away.
pub struct HealthReporter {
    publisher: Publisher<ipc::Service, HealthTopic>,
    record: Health,
    last_ns: Option<u64>,
}

impl HealthReporter {
    /// A reporter for node `name` on `bus`.
    pub fn new(bus: &Bus<ipc::Service>, name: &str) -> anyhow::Result<Self> {
        Ok(Self {
            publisher: bus.publisher()?,
            record: Health::named(name),
            last_ns: None,
        })
    }

    /// Reports `c` if a second has passed since the last report.
    pub fn tick(&mut self, now_ns: u64, c: &Counters) -> anyhow::Result<()> {
        if self
            .last_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < 1_000_000_000)
        {
            return Ok(());
        }
        self.last_ns = Some(now_ns);
        let status = if !c.connected {
            HEALTH_FAULT
        } else if c.errors > self.record.errors {
            HEALTH_DEGRADED
        } else {
            HEALTH_OK
        };
        self.report(now_ns, status, c)
    }

    /// Reports `status` with `c` now, whatever the time of the last report.
    pub fn report(&mut self, now_ns: u64, status: u32, c: &Counters) -> anyhow::Result<()> {
        let r = &mut self.record;
        r.status = status;
        r.messages_in = c.messages_in;
        r.messages_out = c.messages_out;
        r.errors = c.errors;
        r.last_error_code = c.last_error_code;
        self.publisher.publish(now_ns, r)?;
        Ok(())
    }
}

/// Why [`drive`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// The node's source ended, or it reached its count.
    Done,
    /// `stop` said so.
    Stopped,
}

/// Steps `node` until it ends or `stop()` says so, reporting its health on `bus` once a second
/// (on the bus's clock), then finishes it. An error of a step is returned after the node has
/// been finished and its `fault` reported.
pub fn drive(
    node: &mut dyn Node,
    bus: &Bus<ipc::Service>,
    stop: &dyn Fn() -> bool,
) -> anyhow::Result<Ended> {
    drive_with(node, bus, stop, |_| Ok(true))
}

/// [`drive`], with `after` called after every step (a command showing what the node did):
/// `Ok(false)` from it stops the node as `stop()` would.
pub fn drive_with<N: Node + ?Sized>(
    node: &mut N,
    bus: &Bus<ipc::Service>,
    stop: &dyn Fn() -> bool,
    mut after: impl FnMut(&mut N) -> anyhow::Result<bool>,
) -> anyhow::Result<Ended> {
    let mut health = HealthReporter::new(bus, node.name())?;
    let clock = bus.clock().clone();
    let result = loop {
        if stop() {
            break Ok(Ended::Stopped);
        }
        let now = clock.now_ns();
        let step = node.step(now);
        // A report that cannot be published is the bus's trouble, not a reason to stop the
        // node's work (the supervisor sees the silence).
        if let Err(e) = health.tick(clock.now_ns(), &node.counters()) {
            tracing::warn!(node = node.name(), error = %e, "health not published");
        }
        let step = match step {
            Ok(s) => s,
            Err(e) => break Err(e),
        };
        match after(node) {
            Ok(true) => {}
            Ok(false) => break Ok(Ended::Stopped),
            Err(e) => break Err(e),
        }
        match step {
            Step::Busy | Step::Idle => {}
            Step::Wait(d) => std::thread::sleep(d.min(Duration::from_millis(100))),
            Step::Ended => break Ok(Ended::Done),
        }
    };
    let finished = node.finish(clock.now_ns());
    let mut c = node.counters();
    let last = match &result {
        Err(_) => {
            c.connected = false;
            health.report(clock.now_ns(), HEALTH_FAULT, &c)
        }
        Ok(_) => health.report(clock.now_ns(), HEALTH_OK, &c),
    };
    if let Err(e) = last {
        tracing::warn!(node = node.name(), error = %e, "last health not published");
    }
    let ended = result?;
    finished?;
    Ok(ended)
}

/// The tests' scratch directories (shared with the workspace's integration tests).
#[cfg(test)]
#[path = "../../tests/common/scratch.rs"]
mod scratch;

//! Supervision: every node runs under a [`RestartPolicy`] — as a thread of the daemon, or as
//! a process of its own (`--split`) — and a node that keeps failing puts the system into the
//! `fault` state, published on `health` (node `supervisor`) and from there on `fusion/pose` and
//! the gateway's registers. No failure is only a log line.
//!
//! The policy is the shape of dora's `restart_policy`: restart on failure (or always, or
//! never), after a delay that starts at `initial_delay_s` and doubles up to `max_delay_s`, at
//! most `max_restarts` times within `window_s`. Beyond that the node is in fault; it is still
//! tried again every `retry_in_fault_s` (a camera replugged after an hour comes back), and
//! the fault clears once it has run for `window_s` without failing. [`Supervision`] is that
//! rule as a pure state machine on a time passed in.

use crate::{drive, Counters, Ended, HealthReporter, Node};
use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{Health, HEALTH_DEGRADED, HEALTH_FAULT, HEALTH_OK};
use agvloc_bus::topic::{FusionPoseTopic, HealthTopic};
use agvloc_bus::{ipc, Bus};
use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The name the supervisor reports under on `health`.
pub const SUPERVISOR_NODE: &str = "supervisor";

/// `last_error_code` of a node the supervisor reports for: it failed and restarts.
pub const ERROR_RESTARTING: u32 = 100;
/// `last_error_code`: it failed too often and is in fault (tried again now and then).
pub const ERROR_IN_FAULT: u32 = 101;
/// `last_error_code`: it ended and is not restarted (its source ended; policy `never`).
pub const ERROR_FINISHED: u32 = 102;

/// When a node is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// Never: a failure puts the system into fault at once.
    Never,
    /// When it fails (an error, a panic, a process that dies).
    OnFailure,
    /// Also when it ends by itself.
    Always,
}

/// The restart policy of every node.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RestartPolicy {
    /// When to restart.
    pub restart: Restart,
    /// Restarts allowed within `window_s`; one more failure is a fault.
    pub max_restarts: u32,
    /// The window, s; a node that has run this long without failing is well again.
    pub window_s: f64,
    /// The first restart's delay, s; it doubles with each failure in the window.
    pub initial_delay_s: f64,
    /// The longest delay, s.
    pub max_delay_s: f64,
    /// A node in fault is tried again this often, s (0: never again).
    pub retry_in_fault_s: f64,
}

impl Default for RestartPolicy {
    /// On failure, 0.5 s doubling to 8 s, at most 5 restarts a minute, retried every 30 s in
    /// fault.
    fn default() -> Self {
        Self {
            restart: Restart::OnFailure,
            max_restarts: 5,
            window_s: 60.0,
            initial_delay_s: 0.5,
            max_delay_s: 8.0,
            retry_in_fault_s: 30.0,
        }
    }
}

impl RestartPolicy {
    /// Checks every value; the error says which and why.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64, lo: f64, hi: f64| v.is_finite() && (lo..=hi).contains(&v);
        if !(1..=1000).contains(&self.max_restarts) {
            return Err(format!("max_restarts = {}: 1 to 1000", self.max_restarts));
        }
        if !ok(self.window_s, 1.0, 86_400.0) {
            return Err(format!("window_s = {}: 1 to 86400 s", self.window_s));
        }
        if !ok(self.initial_delay_s, 0.01, 600.0) {
            return Err(format!(
                "initial_delay_s = {}: 0.01 to 600 s",
                self.initial_delay_s
            ));
        }
        if !ok(self.max_delay_s, self.initial_delay_s, 3600.0) {
            return Err(format!(
                "max_delay_s = {}: from initial_delay_s to 3600 s",
                self.max_delay_s
            ));
        }
        if !(self.retry_in_fault_s == 0.0 || ok(self.retry_in_fault_s, 1.0, 86_400.0)) {
            return Err(format!(
                "retry_in_fault_s = {}: 0 (never) or 1 to 86400 s",
                self.retry_in_fault_s
            ));
        }
        Ok(())
    }
}

/// How one run of a node ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// It ended by itself (its source ended).
    Done,
    /// It was asked to stop.
    Stopped,
    /// It failed: an error, a panic, a process that died; why.
    Failed(String),
}

/// What to do after a run ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Start it again at this time, ns; `fault`: the system is in fault meanwhile.
    Restart {
        /// When.
        at_ns: u64,
        /// Whether it has failed too often.
        fault: bool,
    },
    /// Leave it: it finished, or it was stopped.
    Finished,
    /// Leave it, in fault for good (policy `never`, or no retries in fault).
    GaveUp,
}

/// The restart rule of one node, on times passed in.
#[derive(Debug, Clone)]
pub struct Supervision {
    policy: RestartPolicy,
    failures_ns: VecDeque<u64>,
    delay_s: f64,
    started_ns: Option<u64>,
    fault: bool,
    restarts: u64,
}

impl Supervision {
    /// A node under `policy`.
    pub fn new(policy: RestartPolicy) -> Self {
        Self {
            delay_s: policy.initial_delay_s,
            policy,
            failures_ns: VecDeque::new(),
            started_ns: None,
            fault: false,
            restarts: 0,
        }
    }

    /// It started at `now_ns`.
    pub fn started(&mut self, now_ns: u64) {
        self.started_ns = Some(now_ns);
    }

    /// Whether the system is in fault because of this node, at `now_ns`: a node in fault
    /// that has run for a window since its last start is well again.
    pub fn fault(&mut self, now_ns: u64) -> bool {
        if self.fault
            && self
                .started_ns
                .is_some_and(|s| now_ns.saturating_sub(s) >= secs_ns(self.policy.window_s))
        {
            self.fault = false;
            self.failures_ns.clear();
            self.delay_s = self.policy.initial_delay_s;
        }
        self.fault
    }

    /// Restarts so far.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// A run ended at `now_ns` with `outcome`.
    pub fn ended(&mut self, now_ns: u64, outcome: &Outcome) -> Decision {
        let ran_ns = self.started_ns.map_or(0, |s| now_ns.saturating_sub(s));
        self.started_ns = None;
        let p = self.policy;
        match outcome {
            Outcome::Stopped => return Decision::Finished,
            Outcome::Done if p.restart != Restart::Always => return Decision::Finished,
            Outcome::Failed(_) if p.restart == Restart::Never => {
                self.fault = true;
                return Decision::GaveUp;
            }
            Outcome::Done | Outcome::Failed(_) => {}
        }
        let window = secs_ns(p.window_s);
        if ran_ns >= window && !self.fault {
            // It ran well for a whole window: this is a new episode.
            self.failures_ns.clear();
            self.delay_s = p.initial_delay_s;
        }
        while self
            .failures_ns
            .front()
            .is_some_and(|&t| now_ns.saturating_sub(t) > window)
        {
            self.failures_ns.pop_front();
        }
        self.restarts += 1;
        if self.fault || self.failures_ns.len() >= p.max_restarts as usize {
            self.fault = true;
            if p.retry_in_fault_s == 0.0 {
                return Decision::GaveUp;
            }
            return Decision::Restart {
                at_ns: now_ns.saturating_add(secs_ns(p.retry_in_fault_s)),
                fault: true,
            };
        }
        self.failures_ns.push_back(now_ns);
        let at_ns = now_ns.saturating_add(secs_ns(self.delay_s));
        self.delay_s = (self.delay_s * 2.0).min(p.max_delay_s);
        Decision::Restart {
            at_ns,
            fault: false,
        }
    }
}

fn secs_ns(s: f64) -> u64 {
    (s * 1e9) as u64
}

/// Builds a node on the bus it is given (a thread of the daemon).
pub type Factory = Arc<dyn Fn(&Bus<ipc::Service>) -> anyhow::Result<Box<dyn Node>> + Send + Sync>;

/// How a node is run.
#[derive(Clone)]
pub enum Worker {
    /// As a thread of this process.
    Thread(Factory),
    /// As a process of its own: this program with these arguments.
    Process(std::path::PathBuf, Vec<String>),
}

/// What a supervised node is doing.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum NodeState {
    /// Being created (its device opened).
    Starting,
    /// Running (since host time `since_ns`; its process id when split).
    Running {
        /// Since when.
        since_ns: u64,
        /// Its process, when it runs as one.
        pid: Option<u32>,
    },
    /// Failed; restarting at `at_ns`.
    Restarting {
        /// When.
        at_ns: u64,
        /// Why it failed.
        reason: String,
        /// Whether it failed too often (the system is in fault).
        fault: bool,
    },
    /// Ended and not restarted.
    Finished,
    /// Failed and not restarted: the system is in fault.
    GaveUp {
        /// Why it failed last.
        reason: String,
    },
}

/// One supervised node's state and history.
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeReport {
    /// Its name.
    pub node: String,
    /// What it does now.
    #[serde(flatten)]
    pub state: NodeState,
    /// Times it was restarted.
    pub restarts: u64,
    /// Its failures, the last few: (host ns, why).
    pub failures: Vec<(u64, String)>,
}

struct Slot {
    report: NodeReport,
    supervision: Supervision,
    /// Whether it has put out its own `health` since it last started.
    reported: bool,
    /// Whether its first start has been decided (it ran and reported, or it failed).
    tried: bool,
    /// Whether its fault is the system's.
    critical: bool,
}

const FAILURES_KEPT: usize = 8;

/// The supervisor: starts every node under the policy, reports on `health`, stops them all.
pub struct Supervisor {
    domain: String,
    policy: RestartPolicy,
    nodes: Vec<(String, Worker, bool)>,
    stop: Arc<AtomicBool>,
}

/// What the supervisor's loop tells its caller each tick (for `sd_notify`, a live line).
#[derive(Debug, Clone)]
pub struct Tick {
    /// Every node has run and reported its health since it last started.
    pub all_up: bool,
    /// Every node's first start is decided: it runs, or it failed and is being retried.
    pub all_tried: bool,
    /// A `fusion/pose` arrived within the last second.
    pub poses_flowing: bool,
    /// The fusion node reported its own health within the last 3 s (it is alive, with or
    /// without a fix).
    pub fusion_alive: bool,
    /// The system is in fault: a critical node failed too often.
    pub fault: bool,
    /// The nodes.
    pub nodes: Vec<NodeReport>,
}

/// What the loop keeps between ticks.
struct Watch {
    last_pose_ns: Option<u64>,
    last_fusion_ns: Option<u64>,
    last_proxy_ns: u64,
    last_cleanup_ns: u64,
    last_status: Option<u32>,
}

impl Supervisor {
    /// A supervisor of nothing yet, on bus domain `domain`.
    pub fn new(domain: &str, policy: RestartPolicy) -> Self {
        Self {
            domain: domain.to_owned(),
            policy,
            nodes: Vec::new(),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Adds node `name`, run by `worker`; when it is `critical`, its fault is the system's
    /// (published on every pose), otherwise only its own (on `health`).
    pub fn add(&mut self, name: &str, worker: Worker, critical: bool) {
        self.nodes.push((name.to_owned(), worker, critical));
    }

    /// The flag that stops every node (set it from a signal handler's watcher).
    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    /// Runs every node until `stop()` says so, calling `on_tick` ten times a second; then
    /// stops them all (also when the supervisor's own bus fails) and returns their reports.
    pub fn run(
        self,
        stop: &dyn Fn() -> bool,
        on_tick: &mut dyn FnMut(&Tick),
    ) -> anyhow::Result<Vec<NodeReport>> {
        let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
        let bus = Bus::<ipc::Service>::open(&self.domain, SUPERVISOR_NODE, clock.clone())?;
        let health_sub = bus.subscriber::<HealthTopic>()?;
        let poses = bus.subscriber::<FusionPoseTopic>()?;
        let mut own = HealthReporter::new(&bus, SUPERVISOR_NODE)?;
        let mut proxies: BTreeMap<String, agvloc_bus::Publisher<ipc::Service, HealthTopic>> =
            BTreeMap::new();
        for (name, _, _) in &self.nodes {
            proxies.insert(name.clone(), bus.publisher::<HealthTopic>()?);
        }
        let mut slots = BTreeMap::new();
        let mut threads = Vec::new();
        for (name, worker, critical) in &self.nodes {
            let slot = Arc::new(Mutex::new(Slot {
                report: NodeReport {
                    node: name.clone(),
                    state: NodeState::Starting,
                    restarts: 0,
                    failures: Vec::new(),
                },
                supervision: Supervision::new(self.policy),
                reported: false,
                tried: false,
                critical: *critical,
            }));
            slots.insert(name.clone(), slot.clone());
            let (name, worker, domain, stop) = (
                name.clone(),
                worker.clone(),
                self.domain.clone(),
                self.stop.clone(),
            );
            let clock = clock.clone();
            let spawned = std::thread::Builder::new()
                .name(format!("node-{name}"))
                .spawn(move || supervise(&name, &worker, &domain, &slot, &stop, clock));
            match spawned {
                Ok(t) => threads.push(t),
                Err(e) => {
                    self.stop.store(true, Ordering::SeqCst);
                    join(threads);
                    return Err(e.into());
                }
            }
        }
        let mut watch = Watch {
            last_pose_ns: None,
            last_fusion_ns: None,
            last_proxy_ns: 0,
            last_cleanup_ns: 0,
            last_status: None,
        };
        let result = loop {
            if stop() {
                self.stop.store(true, Ordering::SeqCst);
            }
            let tick = self.tick(
                &clock,
                &bus,
                &health_sub,
                &poses,
                &mut own,
                &mut proxies,
                &slots,
                &mut watch,
            );
            match tick {
                Ok(t) => on_tick(&t),
                // The nodes run on without the supervisor's bus; stop them, say why.
                Err(e) => break Err(e),
            }
            if self.stop.load(Ordering::SeqCst) {
                break Ok(());
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        self.stop.store(true, Ordering::SeqCst);
        join(threads);
        result?;
        let reports = slots.values().map(|s| lock(s).report.clone()).collect();
        Ok(reports)
    }

    #[allow(clippy::too_many_arguments)]
    fn tick(
        &self,
        clock: &Arc<dyn Clock>,
        bus: &Bus<ipc::Service>,
        health_sub: &agvloc_bus::Subscriber<ipc::Service, HealthTopic>,
        poses: &agvloc_bus::Subscriber<ipc::Service, FusionPoseTopic>,
        own: &mut HealthReporter,
        proxies: &mut BTreeMap<String, agvloc_bus::Publisher<ipc::Service, HealthTopic>>,
        slots: &BTreeMap<String, Arc<Mutex<Slot>>>,
        w: &mut Watch,
    ) -> anyhow::Result<Tick> {
        let now = clock.now_ns();
        while poses.receive()?.is_some() {
            w.last_pose_ns = Some(now);
        }
        while let Some(m) = health_sub.receive()? {
            let name = m.payload.node_name();
            // Its own report, not one of ours on its behalf.
            let own_report = m.payload.last_error_code < ERROR_RESTARTING;
            if name == "fusion" && own_report {
                w.last_fusion_ns = Some(now);
            }
            if let Some(slot) = slots.get(&name) {
                let mut s = lock(slot);
                if matches!(s.report.state, NodeState::Running { .. }) && own_report {
                    s.reported = true;
                    s.tried = true;
                }
            }
        }
        let mut fault = false;
        let mut restarting = false;
        let (mut all_up, mut all_tried) = (true, true);
        let mut reports = Vec::new();
        let (mut restarts, mut failures) = (0u64, 0u64);
        for slot in slots.values() {
            let mut s = lock(slot);
            let in_fault =
                s.supervision.fault(now) || matches!(s.report.state, NodeState::GaveUp { .. });
            fault |= in_fault && s.critical;
            let down = matches!(
                s.report.state,
                NodeState::Restarting { .. } | NodeState::GaveUp { .. }
            );
            restarting |= down;
            s.tried |= down || matches!(s.report.state, NodeState::Finished);
            all_up &= matches!(s.report.state, NodeState::Running { .. }) && s.reported;
            all_tried &= s.tried;
            restarts += s.report.restarts;
            failures += s.report.failures.len() as u64;
            reports.push(s.report.clone());
        }
        let status = if fault {
            HEALTH_FAULT
        } else if restarting {
            HEALTH_DEGRADED
        } else {
            HEALTH_OK
        };
        // Once a second, and at once when the system's state changes.
        if now.saturating_sub(w.last_proxy_ns) >= 1_000_000_000 || w.last_status != Some(status) {
            w.last_proxy_ns = now;
            w.last_status = Some(status);
            // On behalf of every node that is not running: its state, so that `agvloc
            // status` and the gateway see the failure at once, not a silence.
            for r in &reports {
                let code = match &r.state {
                    NodeState::Restarting { fault: false, .. } => ERROR_RESTARTING,
                    NodeState::Restarting { fault: true, .. } | NodeState::GaveUp { .. } => {
                        ERROR_IN_FAULT
                    }
                    NodeState::Finished => ERROR_FINISHED,
                    _ => continue,
                };
                if let Some(p) = proxies.get_mut(&r.node) {
                    let h = Health {
                        status: HEALTH_FAULT,
                        last_error_code: code,
                        errors: r.failures.len() as u64,
                        ..Health::named(&r.node)
                    };
                    p.publish(now, &h)?;
                }
            }
            let c = Counters {
                connected: !fault,
                messages_in: reports.len() as u64,
                messages_out: restarts,
                errors: failures,
                last_error_code: if fault { ERROR_IN_FAULT } else { 0 },
            };
            own.report(now, status, &c)?;
        }
        if now.saturating_sub(w.last_cleanup_ns) >= 1_000_000_000 {
            w.last_cleanup_ns = now;
            // The ports of a node process that died (killed) are released here.
            bus.cleanup_dead_nodes();
        }
        let recent =
            |t: Option<u64>, within: u64| t.is_some_and(|t| now.saturating_sub(t) < within);
        Ok(Tick {
            all_up,
            all_tried,
            poses_flowing: recent(w.last_pose_ns, 1_000_000_000),
            fusion_alive: recent(w.last_fusion_ns, 3_000_000_000),
            fault,
            nodes: reports,
        })
    }
}

fn join(threads: Vec<std::thread::JoinHandle<()>>) {
    for t in threads {
        if t.join().is_err() {
            tracing::error!("a supervising thread panicked");
        }
    }
}

fn lock(slot: &Mutex<Slot>) -> std::sync::MutexGuard<'_, Slot> {
    slot.lock().unwrap_or_else(|p| p.into_inner())
}

/// Runs one node under its slot's supervision until stopped or finished.
fn supervise(
    name: &str,
    worker: &Worker,
    domain: &str,
    slot: &Mutex<Slot>,
    stop: &AtomicBool,
    clock: Arc<dyn Clock>,
) {
    loop {
        {
            let mut s = lock(slot);
            s.report.state = NodeState::Starting;
            s.reported = false;
        }
        let outcome = match worker {
            Worker::Thread(factory) => run_thread(name, factory, domain, slot, stop, &clock),
            Worker::Process(exe, args) => run_process(name, exe, args, slot, stop, &clock),
        };
        let now = clock.now_ns();
        let decision = {
            let mut s = lock(slot);
            let d = s.supervision.ended(now, &outcome);
            s.report.restarts = s.supervision.restarts();
            if let Outcome::Failed(why) = &outcome {
                s.report.failures.push((now, why.clone()));
                let n = s.report.failures.len();
                if n > FAILURES_KEPT {
                    s.report.failures.drain(..n - FAILURES_KEPT);
                }
            }
            let reason = match &outcome {
                Outcome::Failed(w) => w.clone(),
                Outcome::Done => "it ended".to_owned(),
                Outcome::Stopped => String::new(),
            };
            s.report.state = match d {
                Decision::Restart { at_ns, fault } => {
                    if fault {
                        tracing::error!(node = name, %reason, "node failed too often: the system is in fault; trying again later");
                    } else {
                        tracing::error!(node = name, %reason, "node failed: restarting");
                    }
                    NodeState::Restarting {
                        at_ns,
                        reason,
                        fault,
                    }
                }
                Decision::Finished => NodeState::Finished,
                Decision::GaveUp => {
                    tracing::error!(node = name, %reason, "node failed: not restarted, the system is in fault");
                    NodeState::GaveUp { reason }
                }
            };
            d
        };
        let Decision::Restart { at_ns, .. } = decision else {
            return;
        };
        while clock.now_ns() < at_ns {
            if stop.load(Ordering::SeqCst) {
                lock(slot).report.state = NodeState::Finished;
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn run_thread(
    name: &str,
    factory: &Factory,
    domain: &str,
    slot: &Mutex<Slot>,
    stop: &AtomicBool,
    clock: &Arc<dyn Clock>,
) -> Outcome {
    let run = std::panic::AssertUnwindSafe(|| -> anyhow::Result<Ended> {
        let bus = Bus::<ipc::Service>::open(domain, name, clock.clone())?;
        let mut node = factory(&bus)?;
        {
            let mut s = lock(slot);
            let now = clock.now_ns();
            s.supervision.started(now);
            s.report.state = NodeState::Running {
                since_ns: now,
                pid: None,
            };
        }
        drive(node.as_mut(), &bus, &|| stop.load(Ordering::SeqCst))
    });
    match std::panic::catch_unwind(run) {
        Ok(Ok(Ended::Done)) => Outcome::Done,
        Ok(Ok(Ended::Stopped)) => Outcome::Stopped,
        Ok(Err(e)) => Outcome::Failed(format!("{e:#}")),
        Err(panic) => Outcome::Failed(format!("panicked: {}", panic_text(&panic))),
    }
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".to_owned())
}

fn run_process(
    name: &str,
    exe: &std::path::Path,
    args: &[String],
    slot: &Mutex<Slot>,
    stop: &AtomicBool,
    clock: &Arc<dyn Clock>,
) -> Outcome {
    use std::os::unix::process::CommandExt;
    let mut command = std::process::Command::new(exe);
    command.args(args).stdin(std::process::Stdio::null());
    // SAFETY: prctl(2) is async-signal-safe; it only asks the kernel to send SIGTERM to the
    // child when the thread that started it ends, so that no node outlives its supervisor
    // (even one killed with SIGKILL).
    unsafe {
        command.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = match command.spawn() {
        Ok(c) => c,
        Err(e) => return Outcome::Failed(format!("cannot start {}: {e}", exe.display())),
    };
    {
        let mut s = lock(slot);
        let now = clock.now_ns();
        s.supervision.started(now);
        s.report.state = NodeState::Running {
            since_ns: now,
            pid: Some(child.id()),
        };
    }
    let mut asked_at: Option<std::time::Instant> = None;
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                return if asked_at.is_some() {
                    Outcome::Stopped
                } else if status.success() {
                    Outcome::Done
                } else {
                    Outcome::Failed(exit_text(name, status))
                };
            }
            Ok(None) => {}
            Err(e) => return Outcome::Failed(format!("cannot wait for the {name} process: {e}")),
        }
        if stop.load(Ordering::SeqCst) {
            match asked_at {
                None => {
                    terminate(child.id());
                    asked_at = Some(std::time::Instant::now());
                }
                Some(at) if at.elapsed() > Duration::from_secs(5) => {
                    tracing::warn!(node = name, "did not stop within 5 s of SIGTERM: killed");
                    let _ = child.kill();
                }
                Some(_) => {}
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn exit_text(name: &str, status: std::process::ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("the {name} process exited with status {c}"),
        (None, Some(sig)) => format!("the {name} process was killed by signal {sig}"),
        _ => format!("the {name} process ended: {status}"),
    }
}

/// Asks process `pid` to stop (SIGTERM).
fn terminate(pid: u32) {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return;
    };
    // SAFETY: kill(2) with a pid this process spawned and has not reaped, and a valid signal.
    unsafe {
        libc::kill(pid, libc::SIGTERM);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn failed() -> Outcome {
        Outcome::Failed("boom".into())
    }

    #[test]
    fn a_failing_node_is_restarted_with_a_doubling_delay_then_put_in_fault() {
        let p = RestartPolicy::default();
        let mut s = Supervision::new(p);
        let mut t = 0;
        let mut delays = Vec::new();
        for _ in 0..5 {
            s.started(t);
            t += S / 10; // it fails 0.1 s after each start
            match s.ended(t, &failed()) {
                Decision::Restart { at_ns, fault } => {
                    assert!(!fault);
                    delays.push((at_ns - t) as f64 / S as f64);
                    t = at_ns;
                }
                d => panic!("{d:?}"),
            }
        }
        assert_eq!(delays, [0.5, 1.0, 2.0, 4.0, 8.0]);
        assert!(!s.fault(t));
        // The sixth failure within the minute: fault, tried again in 30 s.
        s.started(t);
        let d = s.ended(t + S / 10, &failed());
        assert_eq!(
            d,
            Decision::Restart {
                at_ns: t + S / 10 + 30 * S,
                fault: true
            }
        );
        assert!(s.fault(t + S));
        assert_eq!(s.restarts(), 6);
        // Tried again, it runs for a minute: the fault clears, and the next failure is the
        // first of a new episode.
        let t = t + 31 * S;
        s.started(t);
        assert!(s.fault(t + 59 * S));
        assert!(!s.fault(t + 60 * S));
        match s.ended(t + 61 * S, &failed()) {
            Decision::Restart { at_ns, fault } => {
                assert!(!fault);
                assert_eq!(at_ns - (t + 61 * S), S / 2);
            }
            d => panic!("{d:?}"),
        }
    }

    #[test]
    fn failures_spread_wider_than_the_window_are_each_a_first() {
        let mut s = Supervision::new(RestartPolicy::default());
        for k in 0..20u64 {
            let t = k * 61 * S;
            s.started(t);
            // Ran for 61 s each time: never more than one failure in a window.
            match s.ended(t + 61 * S - 1, &failed()) {
                Decision::Restart { at_ns, fault } => {
                    assert!(!fault, "failure {k}");
                    assert_eq!(at_ns - (t + 61 * S - 1), S / 2, "failure {k}");
                }
                d => panic!("{d:?}"),
            }
        }
    }

    #[test]
    fn stop_ends_and_never_are_honoured() {
        let mut s = Supervision::new(RestartPolicy::default());
        s.started(0);
        assert_eq!(s.ended(S, &Outcome::Stopped), Decision::Finished);
        assert_eq!(s.ended(S, &Outcome::Done), Decision::Finished);
        let mut always = Supervision::new(RestartPolicy {
            restart: Restart::Always,
            ..RestartPolicy::default()
        });
        assert!(matches!(
            always.ended(S, &Outcome::Done),
            Decision::Restart { fault: false, .. }
        ));
        let mut never = Supervision::new(RestartPolicy {
            restart: Restart::Never,
            ..RestartPolicy::default()
        });
        assert_eq!(never.ended(S, &failed()), Decision::GaveUp);
        assert!(never.fault(2 * S));
        let mut no_retry = Supervision::new(RestartPolicy {
            max_restarts: 1,
            retry_in_fault_s: 0.0,
            ..RestartPolicy::default()
        });
        assert!(matches!(
            no_retry.ended(S, &failed()),
            Decision::Restart { .. }
        ));
        assert_eq!(no_retry.ended(2 * S, &failed()), Decision::GaveUp);
    }

    #[test]
    fn absurd_policies_are_refused() {
        let bad = [
            RestartPolicy {
                max_restarts: 0,
                ..Default::default()
            },
            RestartPolicy {
                window_s: f64::NAN,
                ..Default::default()
            },
            RestartPolicy {
                initial_delay_s: 10.0,
                max_delay_s: 1.0,
                ..Default::default()
            },
            RestartPolicy {
                retry_in_fault_s: 0.5,
                ..Default::default()
            },
        ];
        for p in bad {
            assert!(p.validate().is_err(), "{p:?}");
        }
        assert!(RestartPolicy::default().validate().is_ok());
    }
}

//! Helpers of the whole-stack tests: child processes of the real `agvloc` binary, killed when
//! a test ends however it ends, and waits with a watchdog instead of sleeps.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Lines};
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long a condition may take before the test fails instead of hanging. Generous: it is a
/// watchdog, not a timing assertion.
pub const WATCHDOG: Duration = Duration::from_secs(60);

/// The independent Foxglove reader's script.
pub const FOXGLOVE_READER: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/python/foxglove_reader.py"
);

/// `tests/python/foxglove_reader.py ARGS…` (an independent reader of what agvloc gives
/// Foxglove: the PyPI `mcap` reader, Foxglove's published protobuf schemas, a plain
/// `websockets` client), which must succeed; its JSON.
pub fn foxglove_reader(args: &[&str]) -> serde_json::Value {
    let out = Command::new("python3")
        .arg(FOXGLOVE_READER)
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "foxglove_reader.py {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader prints JSON")
}

/// Runs `agvloc ARGS…` to its end.
pub fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run agvloc: {e}"))
}

mod scratch;
#[allow(unused_imports)] // Each test binary uses its own part of the helpers.
pub use scratch::{scratch_dir, Scratch};

/// A bus domain no other test (or running system) uses.
pub fn domain(tag: &str) -> String {
    format!("it{}{tag}", std::process::id())
}

/// A running `agvloc` with its stdout as lines. A watchdog kills it if it is still running
/// after [`WATCHDOG`] × 2, so that a test waiting on it fails instead of hanging.
pub struct Agvloc {
    pub child: Child,
    pub lines: Lines<BufReader<ChildStdout>>,
    watchdog: Watchdog,
}

impl Agvloc {
    /// Starts `agvloc --domain DOMAIN ARGS…`.
    pub fn spawn(domain: &str, args: &[&str]) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_agvloc"))
            .arg("--domain")
            .arg(domain)
            .args(args)
            .stdout(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()
            .expect("agvloc starts");
        let lines = BufReader::new(child.stdout.take().expect("stdout")).lines();
        let watchdog = Watchdog::guard(child.id());
        Self {
            child,
            lines,
            watchdog,
        }
    }

    /// The next line of stdout, parsed as JSON.
    pub fn next_json(&mut self) -> serde_json::Value {
        let line = self
            .lines
            .next()
            .expect("agvloc printed a line")
            .expect("readable stdout");
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"))
    }

    /// Waits for the process to end and returns whether it succeeded.
    pub fn wait_success(&mut self) -> bool {
        let ok = self.child.wait().expect("wait").success();
        self.watchdog.disarm();
        ok
    }
}

impl Drop for Agvloc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.watchdog.disarm();
    }
}

/// Kills a child process still running after 2 × [`WATCHDOG`], so that a test waiting on it
/// fails instead of hanging. Dropping the guard (or setting `done`) disarms it.
pub struct Watchdog {
    done: Arc<AtomicBool>,
}

impl Watchdog {
    /// Arms a watchdog for process `pid`.
    pub fn guard(pid: u32) -> Self {
        Self::guard_for(pid, 2 * WATCHDOG)
    }

    /// Arms a watchdog for process `pid` that kills it after `limit` (a process that is meant
    /// to run long: far beyond its own length, never a timing assertion).
    pub fn guard_for(pid: u32, limit: Duration) -> Self {
        let done = Arc::new(AtomicBool::new(false));
        let flag = done.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            while start.elapsed() < limit {
                if flag.load(Ordering::SeqCst) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if !flag.load(Ordering::SeqCst) {
                eprintln!("watchdog: killing pid {pid}, still running after {limit:?}");
                let _ = Command::new("kill").arg("-9").arg(pid.to_string()).status();
            }
        });
        Self { done }
    }

    /// The process ended: nothing to kill.
    pub fn disarm(&self) {
        self.done.store(true, Ordering::SeqCst);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.disarm();
    }
}

/// Polls `cond` until it holds; panics with `what` when the watchdog runs out.
pub fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < WATCHDOG, "watchdog: {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Runs `script` with bash in a private network + PID namespace, in `dir`, with `$A` the agvloc
/// binary and `$D` a bus domain of its own. Returns the script's stdout; panics with its stderr
/// when it fails.
pub fn in_namespace(dir: &std::path::Path, tag: &str, script: &str) -> String {
    let prelude = format!(
        "set -euo pipefail\ncd '{}'\nA='{}'\nD='{}'\nip link set lo up\n\
         # Waits (at most 60 s) until FILE is not empty.\n\
         ready() {{ for _ in $(seq 600); do [ -s \"$1\" ] && return 0; sleep 0.1; done; echo \"$1 stayed empty\" >&2; return 1; }}\n",
        dir.display(),
        env!("CARGO_BIN_EXE_agvloc"),
        domain(tag)
    );
    let child = Command::new("unshare")
        .args([
            "--net",
            "--pid",
            "--fork",
            "--kill-child",
            "--mount-proc",
            "bash",
            "-c",
        ])
        .arg(prelude + script)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot run unshare (util-linux) for a private network namespace: {e}")
        });
    let watchdog = Watchdog::guard(child.id());
    let out = child
        .wait_with_output()
        .expect("the namespace's script ends");
    watchdog.disarm();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("unshare failed") || stderr.contains("Operation not permitted") {
        panic!("cannot make a private network namespace (needs root or user namespaces): {stderr}");
    }
    if !out.status.success() {
        // What every process said, to tell why.
        let mut logs = String::new();
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "err" || x == "log") {
                let text = std::fs::read_to_string(&p).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(10).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                logs += &format!("--- {}\n{}\n", p.display(), tail.join("\n"));
            }
        }
        panic!("the script failed ({}):\n{stderr}\n{logs}", out.status);
    }
    String::from_utf8_lossy(&out.stdout).into_owned()
}

pub fn json_file(dir: &std::path::Path, name: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{name} is not JSON ({e}): {text}"))
}

/// A reader of `fusion/pose` that gets every pose of an `agvloc fusion --lossless` node fed
/// by a replay as fast as possible: the topic created without overflow (the publisher
/// returned, which only holds it so, must live as long as the reader), then subscribed. A
/// plain subscriber would create it with overflow, and a test thread descheduled while the
/// node publishes more than the topic's buffer would lose the oldest poses.
pub fn lossless_pose_reader(
    bus: &agvloc_bus::Bus<agvloc_bus::ipc::Service>,
) -> (
    agvloc_bus::Publisher<agvloc_bus::ipc::Service, agvloc_bus::topic::FusionPoseTopic>,
    agvloc_bus::Subscriber<agvloc_bus::ipc::Service, agvloc_bus::topic::FusionPoseTopic>,
) {
    let holder = bus
        .publisher_with(agvloc_bus::Delivery::Lossless)
        .expect("fusion/pose created without overflow");
    assert!(!holder.overflows(), "fusion/pose existed before the reader");
    (holder, bus.subscriber().expect("fusion/pose subscribed"))
}

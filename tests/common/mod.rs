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

/// Runs `agvloc ARGS…` to its end.
pub fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run agvloc: {e}"))
}

/// An empty directory of this test process's own, `tag` telling tests apart.
pub fn scratch_dir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("agvloc-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("cannot create {}: {e}", d.display()));
    d
}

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
        let done = Arc::new(AtomicBool::new(false));
        let flag = done.clone();
        std::thread::spawn(move || {
            let start = Instant::now();
            while start.elapsed() < 2 * WATCHDOG {
                if flag.load(Ordering::SeqCst) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            if !flag.load(Ordering::SeqCst) {
                eprintln!(
                    "watchdog: killing pid {pid}, still running after {:?}",
                    2 * WATCHDOG
                );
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

//! The whole hall through the real wire: `agvloc mock hall` plays the simulated hall as device
//! traffic (Pelco-D and XBus on pseudo-terminals, PLC telegrams over UDP, the camera as a GigE
//! Vision device), `agvloc run` localises from it with the config the hall wrote, and an
//! independent Modbus client (pymodbus, `scripts/hall-score`) polls the register map at 10 Hz
//! like a PLC and scores every pose it read against the hall's ground truth, at the pose time
//! the registers carry. `scripts/hall-run` runs the three in a private network and PID
//! namespace (the camera's discovery broadcasts never leave it; every process ends with it).
//!
//! One test per scenario; they run one at a time (each is a whole hall in real time on the
//! machine's cores). What each asserts is what the PLC sees and the truth, never a time limit.
#![cfg(feature = "aravis")]
// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{json_file, scratch_dir, Scratch, Watchdog};
use serde_json::Value;
use std::sync::Mutex;

/// One hall at a time.
static ONE_HALL: Mutex<()> = Mutex::new(());

/// Plays `scenario` for `duration_s` and returns the score (with the hall's and the daemon's
/// reports). For a scenario with events, the black box must hold the episode: from a second
/// before the first event to three after the last, the poses, the health reports and each of
/// `recorded` (raw device traffic, the topics the episode is about).
fn hall(scenario: &str, seed: u64, duration_s: u32, recorded: &[&str]) -> (Scratch, Value) {
    hall_of(scenario, 1, seed, duration_s, recorded)
}

/// [`hall`] with `cameras` camera chains.
fn hall_of(
    scenario: &str,
    cameras: u8,
    seed: u64,
    duration_s: u32,
    recorded: &[&str],
) -> (Scratch, Value) {
    let _one = ONE_HALL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch_dir(&format!("hall-{scenario}-{cameras}"));
    let child =
        std::process::Command::new(concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/hall-run"))
            .args(["--scenario", scenario, "--seed", &seed.to_string()])
            .args(["--cameras", &cameras.to_string()])
            .args(["--duration-s", &duration_s.to_string()])
            .arg("--out")
            .arg(&dir)
            .args(["--bin", env!("CARGO_BIN_EXE_agvloc")])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("scripts/hall-run starts");
    // A watchdog against a hang, far beyond the run's own length: not a timing assertion.
    let limit = std::time::Duration::from_secs(u64::from(duration_s) * 3 + 60);
    let watchdog = Watchdog::guard_for(child.id(), limit);
    let out = child.wait_with_output().expect("hall-run ends");
    watchdog.disarm();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "hall-run {scenario} failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        logs(&dir)
    );
    let score: Value = serde_json::from_str(text.trim())
        .unwrap_or_else(|e| panic!("not JSON ({e}): {text}\n{}", logs(&dir)));
    println!(
        "{scenario} seed {seed}: RMSE {} mm, max {} mm, availability {}, σ-bound excesses {}, latency {}",
        score["position_rmse_mm"],
        score["position_max_mm"],
        score["availability"],
        score["bound"]["violations"],
        score["latency_ms"]
    );
    // Whatever the scenario: the hall played every telegram it was not told to hold back, the
    // camera streamed, no node of the daemon failed, the black box recorded the episode, and
    // no pose the PLC was told is valid was beyond the 5 cm a valid pose is bounded by.
    assert!(score["hall"]["frames"].as_u64().unwrap() > 100, "{score}");
    for n in score["daemon"]["nodes"].as_array().unwrap() {
        assert_eq!(n["restarts"], 0, "{n}");
    }
    assert!(std::fs::read_dir(dir.join("bb")).unwrap().count() >= 1);
    let events = json_file(&dir, "ready.json")["events"].clone();
    let times: Vec<f64> = events
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["t_ms"].as_f64().unwrap())
        .collect();
    if let (Some(a), Some(b)) = (times.first(), times.last()) {
        let held = blackbox(&dir, a - 1000.0, b + 3000.0);
        for topic in ["fusion/pose", "health"].iter().chain(recorded) {
            assert!(
                held["topics"][topic].as_u64().unwrap_or(0) > 0,
                "the black box misses {topic} around {events}: {held}"
            );
        }
    }
    let max = score["position_max_mm"].as_f64().unwrap();
    assert!(max < 50.0, "a valid pose {max} mm off the truth: {score}");
    let mut score = score;
    score["dir"] = Value::String(dir.display().to_string());
    (dir, score)
}

/// What the black box of the hall in `dir` holds between two times of agvloc's clock, ms
/// (read by the PyPI `mcap` reader, `scripts/blackbox-span`).
fn blackbox(dir: &std::path::Path, from_ms: f64, to_ms: f64) -> Value {
    let out = std::process::Command::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scripts/blackbox-span"
    ))
    .arg(dir.join("bb"))
    .arg(format!("{from_ms}"))
    .arg(format!("{to_ms}"))
    .output()
    .expect("scripts/blackbox-span runs");
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "blackbox-span: {e}: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

/// The last lines of every process's log, for a failure's message.
fn logs(dir: &std::path::Path) -> String {
    let mut s = String::new();
    for name in ["hall.err", "run.err", "score.err"] {
        let text = std::fs::read_to_string(dir.join(name)).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(8).collect();
        s += &format!(
            "--- {name}\n{}\n",
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    s
}

/// The states the PLC read, in order, with their world times.
fn states(score: &Value) -> Vec<(String, f64)> {
    score["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| {
            (
                v["state"].as_str().unwrap().to_owned(),
                v["t_s"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// The first time after `from_s` that a state was read, if it was.
fn first(states: &[(String, f64)], state: &str, from_s: f64) -> Option<f64> {
    states
        .iter()
        .find(|(s, t)| s == state && *t >= from_s)
        .map(|(_, t)| *t)
}

/// Whether node health bit `name` was clear at some read between `a_s` and `b_s`, and set again
/// by `c_s`.
fn bit_dropped_and_back(score: &Value, name: &str, a_s: f64, b_s: f64, c_s: f64) -> bool {
    let changes: Vec<(f64, bool)> = score["status_changes"]
        .as_array()
        .unwrap()
        .iter()
        // A read that failed says nothing about the bit.
        .filter_map(|c| {
            let healthy = c["healthy"].as_array()?.iter().any(|n| n == name);
            Some((c["t_s"].as_f64().unwrap(), healthy))
        })
        .collect();
    let dropped = changes.iter().any(|&(t, h)| !h && (a_s..b_s).contains(&t));
    let back = changes
        .iter()
        .rev()
        .find(|(t, _)| *t <= c_s)
        .is_some_and(|&(_, h)| h);
    dropped && back
}

#[test]
fn the_plc_reads_the_pose_of_the_simulated_hall_through_every_wire() {
    let (_dir, s) = hall("nominal", 2, 40, &[]);
    // Every telegram of the 40 s went out (10 Hz).
    assert_eq!(s["hall"]["telegrams"], 400, "{s}");
    // A PLC polling at 10 Hz for the 30 s after settling: valid poses all the time, every one
    // scored against the truth at its pose time, within a few millimetres.
    assert!(s["scored"].as_u64().unwrap() >= 250, "{s}");
    assert!(s["availability"].as_f64().unwrap() >= 0.99, "{s}");
    let rmse = s["position_rmse_mm"].as_f64().unwrap();
    assert!(rmse < 10.0, "RMSE {rmse} mm: {s}");
    assert!(first(&states(&s), "tracking", 0.0).is_some(), "{s}");
}

#[test]
fn a_blocked_target_goes_tracking_dead_reckoning_lost_and_back_to_tracking() {
    // Blocked 13-19 s of world time.
    let (_dir, s) = hall("target-blocked", 2, 35, &["camera/frame", "vision/blobs"]);
    let st = states(&s);
    let dr = first(&st, "dead_reckoning", 13.0).expect("dead reckoning after the block");
    let lost = first(&st, "lost", dr).expect("lost 5 s after the last fix");
    let back = first(&st, "tracking", lost).expect("tracking again once the target is back");
    // Dead reckoning a second after the last fix, lost 5 s after it, back once visible.
    assert!((13.5..15.5).contains(&dr), "{st:?}");
    assert!((17.5..20.0).contains(&lost), "{st:?}");
    assert!(back >= 19.0, "{st:?}");
    assert!(
        first(&st, "tracking", 13.5).is_some_and(|t| t >= 19.0),
        "{st:?}"
    );
}

#[test]
fn an_unplugged_imu_is_reported_and_the_pose_stays_valid() {
    // Unplugged 15-20 s.
    let (_dir, s) = hall("imu-unplug", 2, 35, &["raw/imu", "imu/sample"]);
    assert!(bit_dropped_and_back(&s, "imu", 15.0, 20.5, 35.0), "{s}");
    assert!(s["availability"].as_f64().unwrap() >= 0.99, "{s}");
}

#[test]
fn a_plc_that_stops_and_resumes_with_a_jump_is_reported_and_followed_again() {
    // Silent 15-17 s, then the sequence 500 ahead.
    let (_dir, s) = hall("plc-stop", 2, 35, &["raw/plc", "odometry/twist"]);
    assert!(
        bit_dropped_and_back(&s, "odometry", 15.0, 17.5, 35.0),
        "{s}"
    );
    assert!(s["availability"].as_f64().unwrap() >= 0.99, "{s}");
}

#[test]
fn a_camera_that_goes_away_and_comes_back_is_followed_again() {
    // Gone 15-18 s.
    let (_dir, s) = hall("camera-restart", 2, 35, &["camera/frame"]);
    let st = states(&s);
    let dr = first(&st, "dead_reckoning", 15.0).expect("dead reckoning without the camera");
    assert!((15.0..17.0).contains(&dr), "{st:?}");
    let back = first(&st, "tracking", dr).expect("tracking again with the camera back");
    assert!(back >= 18.0, "{st:?}");
    assert!(s["availability"].as_f64().unwrap() >= 0.95, "{s}");
}

#[test]
fn garbage_on_the_serial_lines_changes_nothing_the_plc_sees() {
    // Half a second of random bytes on the IMU's and the platform's lines at 15 s.
    let (dir, s) = hall("serial-garbage", 2, 35, &["raw/imu", "raw/platform"]);
    assert!(s["availability"].as_f64().unwrap() >= 0.99, "{s}");
    // The garbage reached the IMU's driver: the raw traffic the black box recorded in the
    // burst's 0.6 s carries the 10 × 512 random bytes beyond what the same time before held.
    // (The platform's driver discards what waits unread before each command, so its line's
    // garbage is dropped unseen: the head's replies are all the PLC's pose depends on.)
    let t0 = json_file(&dir, "ready.json")["t0_ms"].as_f64().unwrap();
    let burst = blackbox(&dir, t0 + 15_000.0, t0 + 15_600.0);
    let before = blackbox(&dir, t0 + 13_000.0, t0 + 13_600.0);
    let extra = burst["bytes"]["raw/imu"].as_u64().unwrap_or(0) as i64
        - before["bytes"]["raw/imu"].as_u64().unwrap_or(0) as i64;
    assert!(
        extra >= 4_500,
        "raw/imu: {extra} bytes more in the burst: {burst} {before}"
    );
    let st = states(&s);
    assert!(first(&st, "lost", 10.0).is_none(), "{st:?}");
}

#[test]
fn on_the_long_path_both_cameras_hand_over_from_board_to_board_and_the_pose_stays_valid() {
    // The long path's first 90 s with two cameras: seven boards of their own layouts, the
    // daemon's platform nodes choosing and turning each head, the front camera blocked 65-75 s.
    let (_dir, s) = hall_of(
        "long-path-blocked",
        2,
        3,
        90,
        &["vision/pose", "back/camera/frame", "back/platform/state"],
    );
    assert!(s["hall"]["back_frames"].as_u64().unwrap() > 100, "{s}");
    // The heads turned from board to board, as the heads themselves moved: the front one past
    // L1, L2, L3, the back one (2.8 m behind it) later; each to the next board along the row.
    let h = &s["handovers"];
    let each = h["each"].as_array().unwrap();
    let count = |camera: u64| each.iter().filter(|t| t["camera"] == camera).count();
    assert!(count(0) >= 2 && count(1) >= 1, "{h}");
    for t in each {
        let (a, b) = (t["from_target"].as_u64(), t["to_target"].as_u64());
        assert!(
            a.zip(b).is_some_and(|(a, b)| b == a + 1),
            "a turn from {a:?} to {b:?}: {t}"
        );
    }
    // What the PLC read through every hand-over and the block: valid all the time, within a
    // few millimetres, never lost (the other camera sees while one turns or is blocked).
    assert!(h["availability"].as_f64().unwrap() >= 0.99, "{h}");
    assert!(h["position_max_mm"].as_f64().unwrap() < 20.0, "{h}");
    assert!(s["availability"].as_f64().unwrap() >= 0.99, "{s}");
    let rmse = s["position_rmse_mm"].as_f64().unwrap();
    assert!(rmse < 10.0, "RMSE {rmse} mm: {s}");
    let st = states(&s);
    assert!(first(&st, "lost", 10.0).is_none(), "{st:?}");
}

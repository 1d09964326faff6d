//! The PLC driver against the simulated PLC over loopback UDP and TCP, with every fault of the
//! link injected: nothing invalid is accepted, every error is counted, and the valid telegrams
//! give exactly the values the PLC sent and the twist the kinematics says.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::topic::{PlcWheelsTopic, RawPlcTopic};
use agvloc_bus::{ipc, Bus};
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::Arc;

const N: u64 = 50;

/// Faults at indices chosen so that none interacts with another (a reordered telegram is
/// followed by a clean one; the last telegram is clean).
const PLAN: &[(u64, &str)] = &[
    (5, "corrupt"),
    (9, "duplicate"),
    (14, "drop"),
    (20, "reorder"),
    (26, "garbage"),
    (31, "truncate"),
    (37, "range"),
    (43, "magic"),
];

/// Telegrams that never reach the estimator: lost in one way or another, or late.
const UNUSABLE: &[u64] = &[5, 14, 20, 31, 37, 43];

/// An agv.toml of its own for each caller, in a directory of its own (removed when that is
/// dropped): tests run in parallel, and one rewriting a shared file while another's child
/// reads it made the reader see it empty.
fn geometry_file() -> (common::Scratch, std::path::PathBuf) {
    static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    let dir = common::scratch_dir(&format!("plc-{k}"));
    let p = dir.join("agv.toml");
    let mut s = String::new();
    for (name, x, y) in [
        ("FL", 2000, 800),
        ("FR", 2000, -800),
        ("RL", -2000, 800),
        ("RR", -2000, -800),
    ] {
        s += &format!("[[wheel]]\nname = \"{name}\"\nx_mm = {x}.0\ny_mm = {y}.0\n");
    }
    std::fs::write(&p, s).unwrap();
    (dir, p)
}

/// Starts `agvloc [--domain D] plc monitor ARGS…` and returns it with the address it listens
/// on (it binds port 0 and says where on stderr) and its watchdog.
fn spawn_monitor(
    domain: Option<&str>,
    args: &[&str],
    stdout: Stdio,
) -> (std::process::Child, String, common::Watchdog) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_agvloc"));
    if let Some(d) = domain {
        c.args(["--domain", d]);
    }
    let mut monitor = c
        .args(["plc", "monitor"])
        .args(args)
        .stdout(stdout)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let watchdog = common::Watchdog::guard(monitor.id());
    let mut line = String::new();
    BufReader::new(monitor.stderr.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .strip_prefix("listening on ")
        .and_then(|l| l.split_whitespace().next())
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_owned();
    (monitor, addr, watchdog)
}

/// Runs `agvloc [--domain D] mock plc --to TO ARGS… --json` and returns its JSON summary.
fn run_mock_plc(domain: Option<&str>, to: &str, args: &[&str]) -> serde_json::Value {
    let mut c = Command::new(env!("CARGO_BIN_EXE_agvloc"));
    if let Some(d) = domain {
        c.args(["--domain", d]);
    }
    let out = c
        .args(["mock", "plc", "--to", to])
        .args(args)
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Runs the simulated PLC: N telegrams of the test's twist with the faults of PLAN, to `to`;
/// returns its JSON summary.
fn mock_plc(domain: Option<&str>, to: &str) -> serde_json::Value {
    let faults: Vec<String> = PLAN.iter().map(|(i, f)| format!("{f}@{i}")).collect();
    let count = N.to_string();
    let faults = faults.join(",");
    run_mock_plc(
        domain,
        to,
        &[
            "--count",
            &count,
            "--rate-hz",
            "0",
            "--twist",
            "0.3,0.05,2.5",
            "--faults",
            &faults,
        ],
    )
}

/// Waits for a child that prints one JSON object, requires success, and returns the object.
fn exit_json(child: std::process::Child) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn run(scheme: &str) -> serde_json::Value {
    let (_geometry_dir, geometry) = geometry_file();
    let valid = N - UNUSABLE.len() as u64;
    let listen = format!("{scheme}://127.0.0.1:0");
    let count = valid.to_string();
    let geometry = geometry.to_str().unwrap().to_owned();
    let (monitor, addr, _watchdog) = spawn_monitor(
        None,
        &[
            "--listen",
            &listen,
            "--json",
            "--count",
            &count,
            "--geometry",
            &geometry,
        ],
        Stdio::piped(),
    );

    mock_plc(None, &format!("{scheme}://{addr}"));
    exit_json(monitor)
}

/// What the simulated PLC puts in every telegram: the inverse kinematics of the test's twist.
fn test_wheel_commands() -> [(f64, f64); 4] {
    let g = agvloc_fusion::kinematics::Geometry::rectangle(4.0, 1.6).unwrap();
    g.wheel_commands(agvloc_fusion::kinematics::Twist {
        vx_mps: 0.3,
        vy_mps: 0.05,
        omega_radps: 2.5f64.to_radians(),
    })
}

fn check_telegrams(out: &serde_json::Value) {
    let cmds = test_wheel_commands();
    let telegrams = out["telegrams"].as_array().unwrap();
    let seqs: Vec<u64> = telegrams
        .iter()
        .map(|t| t["seq"].as_u64().unwrap())
        .collect();
    let expected: Vec<u64> = (0..N).filter(|i| !UNUSABLE.contains(i)).collect();
    assert_eq!(
        seqs, expected,
        "every valid telegram once, in order, nothing invalid"
    );
    for t in telegrams {
        for i in 0..4 {
            // Bit-exact: JSON carries an f32 widened to f64 without rounding.
            assert_eq!(
                t["steer_deg"][i].as_f64().unwrap() as f32,
                cmds[i].0.to_degrees() as f32
            );
            assert_eq!(t["speed_mps"][i].as_f64().unwrap() as f32, cmds[i].1 as f32);
        }
        let tw = &t["twist"];
        // The simulated PLC sends the inverse kinematics of this twist, in f32.
        assert!((tw["vx_mps"].as_f64().unwrap() - 0.3).abs() < 1e-5, "{tw}");
        assert!((tw["vy_mps"].as_f64().unwrap() - 0.05).abs() < 1e-5, "{tw}");
        assert!(
            (tw["omega_dps"].as_f64().unwrap() - 2.5).abs() < 1e-4,
            "{tw}"
        );
        assert_eq!(t["plc_time_ms"], 5_000 + 100 * t["seq"].as_u64().unwrap());
    }
}

fn check_udp_errors(e: &serde_json::Value) {
    // corrupt → crc; garbage → a datagram without the magic; magic → the same; truncate →
    // length; range → range; duplicate; reorder (late, dropped, not lost); lost: the five that
    // never arrived intact (corrupt, drop, truncate, range, magic).
    assert_eq!(e["crc"], 1, "{e}");
    assert_eq!(e["magic"], 2, "{e}");
    assert_eq!(e["length"], 1, "{e}");
    assert_eq!(e["range"], 1, "{e}");
    assert_eq!(e["duplicate"], 1, "{e}");
    assert_eq!(e["reordered"], 1, "{e}");
    assert_eq!(e["lost"], 5, "{e}");
}

#[test]
fn udp_every_fault_is_counted_and_nothing_invalid_is_accepted() {
    let out = run("udp");
    check_telegrams(&out);
    check_udp_errors(&out["errors"]);
}

/// The driver node publishes what it received on raw/plc; a recording of it, replayed through
/// the same checks, gives the same telegrams and the same error counts.
#[test]
fn recorded_raw_traffic_replays_through_the_driver_with_the_same_result() {
    let domain = format!("it{}plcrec", std::process::id());
    let dir = common::scratch_dir("plc-recorded");
    let file = dir.join("plc.mcap");
    let agvloc = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_agvloc"));
        c.args(["--domain", &domain]);
        c
    };
    // Datagrams the simulated PLC sends: 50, less the dropped one, plus the duplicate and the
    // garbage datagram.
    let chunks = 51;
    let recorder = agvloc()
        .args([
            "record",
            "--out",
            file.to_str().unwrap(),
            "raw/plc",
            "--count",
            &chunks.to_string(),
            "--json",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let _recorder_watchdog = common::Watchdog::guard(recorder.id());
    {
        // Nothing may be published before the recorder listens.
        let bus = Bus::<ipc::Service>::open(&domain, "probe", Arc::new(MonotonicClock)).unwrap();
        let probe = bus.slice_publisher::<RawPlcTopic>(64).unwrap();
        common::wait_until("the recorder subscribes", || probe.subscribers() == 1);
    }
    let valid = N - UNUSABLE.len() as u64;
    let (_geometry_dir, geometry) = geometry_file();
    let (monitor, addr, _monitor_watchdog) = spawn_monitor(
        Some(&domain),
        &[
            "--listen",
            "udp://127.0.0.1:0",
            "--publish",
            "--json",
            "--geometry",
            geometry.to_str().unwrap(),
        ],
        Stdio::piped(),
    );
    // What the driver node publishes: only valid telegrams, exactly as the PLC sent them.
    let bus = Bus::<ipc::Service>::open(&domain, "test", Arc::new(MonotonicClock)).unwrap();
    let wheels = bus.subscriber::<PlcWheelsTopic>().unwrap();
    let sent = mock_plc(Some(&domain), &format!("udp://{addr}"));
    assert_eq!(sent["chunks_sent"], chunks);
    // The recorder ends once it has every datagram; the monitor (a long-running node) is then
    // stopped, after its wheels were taken from the bus (while it lives).
    let rec = exit_json(recorder);
    // The node published one plc/wheels message per valid telegram (44: bus sequence numbers
    // 0..=43). A burst of 44 exceeds the topic's buffer of 32, so the subscriber keeps the
    // newest ones (safe overflow): every one of those must be valid and exact.
    let mut on_bus = Vec::new();
    common::wait_until("the last valid telegram on plc/wheels", || {
        while let Some(m) = wheels.receive().unwrap() {
            on_bus.push(m);
        }
        on_bus.last().is_some_and(|m| m.header.seq == valid - 1)
    });
    let expected: Vec<u32> = (0..N as u32)
        .filter(|i| !UNUSABLE.contains(&u64::from(*i)))
        .collect();
    let tail = &expected[expected.len() - on_bus.len()..];
    assert_eq!(
        on_bus.iter().map(|m| m.payload.plc_seq).collect::<Vec<_>>(),
        tail
    );
    assert!(on_bus
        .windows(2)
        .all(|w| w[1].header.seq == w[0].header.seq + 1));
    let cmds = test_wheel_commands();
    for m in &on_bus {
        for (i, (steer_rad, speed)) in cmds.iter().enumerate() {
            assert_eq!(m.payload.steer_deg[i], steer_rad.to_degrees() as f32);
            assert_eq!(m.payload.speed_mps[i], *speed as f32);
        }
    }
    // Stopped as a node is (SIGTERM), it prints what it took.
    let term = Command::new("kill")
        .args(["-TERM", &monitor.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let live = exit_json(monitor);
    assert_eq!(rec["topics"]["raw/plc"], chunks);

    let (_geometry_dir, geometry) = geometry_file();
    let out = agvloc()
        .args([
            "plc",
            "monitor",
            "--replay",
            file.to_str().unwrap(),
            "--json",
            "--geometry",
        ])
        .arg(&geometry)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    check_telegrams(&out);
    check_udp_errors(&out["errors"]);
    // Live and replayed: the same telegrams with the same reception and event times and the
    // same twists, to the last bit.
    assert_eq!(live["telegrams"], out["telegrams"]);
    assert_eq!(
        live["telegrams"].as_array().map(Vec::len),
        Some(valid as usize)
    );
}

/// The PLC drops its TCP connection and connects again (a PLC restart, a cable): the receiver
/// takes the new connection and carries on.
#[test]
fn tcp_receiver_takes_the_plc_back_after_it_reconnects() {
    let (monitor, addr, _watchdog) = spawn_monitor(
        None,
        &["--listen", "tcp://127.0.0.1:0", "--count", "20", "--json"],
        Stdio::piped(),
    );
    for _ in 0..2 {
        // Each connection's telegrams start at sequence 0 again: the receiver sees a restart.
        run_mock_plc(
            None,
            &format!("tcp://{addr}"),
            &["--count", "10", "--rate-hz", "0"],
        );
    }
    let out = exit_json(monitor);
    assert_eq!(out["telegrams"].as_array().unwrap().len(), 20);
    assert_eq!(out["errors"]["crc"], 0);
}

#[test]
fn tcp_resynchronises_on_the_magic_and_counts_every_fault() {
    let out = run("tcp");
    check_telegrams(&out);
    let e = &out["errors"];
    // On a stream: the corrupt telegram and the cut one (which runs into the next) fail their
    // CRC; the garbage holds a false "AGVO" that fails the version check; a telegram with a bad
    // magic is skipped as garbage (it shows as lost).
    assert_eq!(e["crc"], 2, "{e}");
    assert_eq!(e["version"], 1, "{e}");
    assert_eq!(e["range"], 1, "{e}");
    assert_eq!(e["duplicate"], 1, "{e}");
    assert_eq!(e["reordered"], 1, "{e}");
    assert_eq!(e["lost"], 5, "{e}");
    assert!(e["skipped_bytes"].as_u64().unwrap() > 0);
}

/// The simulated PLC driven by the world simulator: the twist the driver solves from each
/// telegram is the Fig. 15 path's true twist at that telegram's time. (Over TCP: 550 telegrams
/// sent at once would overflow a UDP receive buffer, which may drop them.)
#[test]
fn the_simulated_plc_follows_the_world_simulator() {
    let (_geometry_dir, geometry) = geometry_file();
    let geometry = geometry.to_str().unwrap().to_owned();
    let (monitor, addr, _watchdog) = spawn_monitor(
        None,
        &[
            "--listen",
            "tcp://127.0.0.1:0",
            "--json",
            "--count",
            "550",
            "--geometry",
            &geometry,
        ],
        Stdio::piped(),
    );
    run_mock_plc(
        None,
        &format!("tcp://{addr}"),
        &["--count", "550", "--rate-hz", "0", "--path", "fig15"],
    );
    let out = exit_json(monitor);
    let path = agvloc_mocks::world::Trajectory::paper_fig15();
    let telegrams = out["telegrams"].as_array().unwrap();
    assert_eq!(telegrams.len(), 550);
    for t in telegrams {
        let seq = t["seq"].as_u64().unwrap();
        let truth = path.twist_at(seq as f64 * 0.1);
        let tw = &t["twist"];
        assert!(
            (tw["vx_mps"].as_f64().unwrap() - truth.vx_mps).abs() < 1e-5,
            "{seq}: {tw}"
        );
        assert!(
            (tw["vy_mps"].as_f64().unwrap() - truth.vy_mps).abs() < 1e-5,
            "{seq}: {tw}"
        );
        let omega = tw["omega_dps"].as_f64().unwrap().to_radians();
        assert!((omega - truth.omega_radps).abs() < 1e-5, "{seq}: {tw}");
    }
}

/// A simulated PLC stops on SIGTERM (as a test or a person ends it), saying what it sent.
#[test]
fn the_simulated_plc_stops_when_asked() {
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = format!("udp://{}", sink.local_addr().unwrap());
    let mock = Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args([
            "mock",
            "plc",
            "--to",
            &to,
            "--count",
            "1000000",
            "--rate-hz",
            "100",
            "--json",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _watchdog = common::Watchdog::guard(mock.id());
    let mut buf = [0u8; 256];
    sink.recv(&mut buf).unwrap(); // it is sending
    let term = Command::new("kill")
        .args(["-TERM", &mock.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let out = exit_json(mock);
    let sent = out["chunks_sent"].as_u64().unwrap();
    assert!((1..1_000_000).contains(&sent), "{out}");
}

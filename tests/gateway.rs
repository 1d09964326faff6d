//! The gateway (`agvloc gateway serve`) against independent Modbus clients: pymodbus and
//! mbpoll read register map v1 while the simulated hall drives the pose, the exceptions of the
//! map, the write allow-list, staleness when the pose source dies, and hostile clients.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::FusionPose;
use agvloc_bus::topic::{FusionPoseTopic, GatewayCommandTopic};
use agvloc_bus::{ipc, Bus};
use agvloc_gateway::map::{decode_pose_block, Decoded, WordOrder};
use common::{domain, scratch_dir, wait_until, Agvloc, Watchdog};
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A running gateway: the process, its address, its `--json-status` lines.
struct Gateway {
    child: Child,
    addr: String,
    status: Arc<Mutex<Vec<serde_json::Value>>>,
    _watchdog: Watchdog,
    /// Its config's directory, removed after the process is stopped (`Drop`).
    _dir: common::Scratch,
}

impl Gateway {
    fn start(domain: &str, config: &str) -> Self {
        let dir = scratch_dir(&format!("gw-{domain}"));
        let path = dir.join("gateway.toml");
        std::fs::write(&path, config).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_agvloc"))
            .args([
                "--domain",
                domain,
                "gateway",
                "serve",
                "--bind",
                "127.0.0.1:0",
            ])
            .arg("--config")
            .arg(&path)
            .arg("--json-status")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .stdin(Stdio::null())
            .spawn()
            .unwrap();
        let watchdog = Watchdog::guard(child.id());
        let mut line = String::new();
        BufReader::new(child.stderr.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .strip_prefix("serving Modbus TCP on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .trim()
            .to_owned();
        let status = Arc::new(Mutex::new(Vec::new()));
        let sink = status.clone();
        let out = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if let Ok(j) = serde_json::from_str(&l) {
                    sink.lock().unwrap().push(j);
                }
            }
        });
        Self {
            child,
            addr,
            status,
            _watchdog: watchdog,
            _dir: dir,
        }
    }

    fn port(&self) -> &str {
        self.addr.rsplit(':').next().unwrap()
    }

    /// Runs the pymodbus client against this gateway (`args` after HOST PORT).
    fn client(&self, args: &[&str]) -> Vec<serde_json::Value> {
        let mut all = vec!["127.0.0.1", self.port()];
        all.extend_from_slice(args);
        python(&all)
    }

    /// Waits until the gateway's counters satisfy `cond`.
    fn wait_stats(&self, what: &str, cond: impl Fn(&serde_json::Value) -> bool) {
        let start = std::time::Instant::now();
        loop {
            let last = self.status.lock().unwrap().last().cloned();
            if last.as_ref().is_some_and(|j| cond(&j["stats"])) {
                return;
            }
            assert!(
                start.elapsed() < common::WATCHDOG,
                "watchdog: {what}; last {last:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Gateway {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Waits until the gateway and a subscriber share `gateway/command` in domain `d`.
fn wait_for_command_subscriber(d: &str) {
    wait_until(
        "the gateway and a subscriber meet on gateway/command",
        || {
            Bus::<ipc::Service>::list(d)
                .unwrap()
                .iter()
                .any(|t| t.name == "gateway/command" && t.nodes >= 2)
        },
    );
}

fn python(args: &[&str]) -> Vec<serde_json::Value> {
    let out = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/python/modbus_client.py"
        ))
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "pymodbus client: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn decode(regs: &serde_json::Value) -> Decoded {
    let v: Vec<u16> = regs
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_u64().unwrap() as u16)
        .collect();
    decode_pose_block(&v.try_into().unwrap(), WordOrder::HighFirst)
}

/// The poses on the bus, by their time in ms as registers 10–11 carry it.
fn collect_poses(d: &str) -> Arc<Mutex<HashMap<u32, FusionPose>>> {
    let poses = Arc::new(Mutex::new(HashMap::new()));
    let sink = poses.clone();
    let d = d.to_owned();
    std::thread::spawn(move || {
        let bus = Bus::<ipc::Service>::open(&d, "test-poses", Arc::new(MonotonicClock)).unwrap();
        let sub = bus.subscriber::<FusionPoseTopic>().unwrap();
        loop {
            while let Some(m) = sub.receive().unwrap() {
                let ms = (m.header.t_event_ns / 1_000_000) as u32;
                sink.lock().unwrap().insert(ms, m.payload);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    });
    poses
}

#[test]
fn pymodbus_and_mbpoll_read_the_pose_the_bus_carries_and_a_dead_source_is_a_fault() {
    let d = domain("gwsim");
    let poses = collect_poses(&d);
    let mut sim = Agvloc::spawn(&d, &["sim", "--realtime", "--duration", "600"]);
    let gw = Gateway::start(&d, "stale_ms = 200\n");
    wait_until("the simulation publishes poses", || {
        !poses.lock().unwrap().is_empty()
    });
    // pymodbus at 10 Hz: every valid pose it reads is a pose the bus carried, within the
    // registers' scaling, and the heartbeat advances.
    let reads = gw.client(&["poll", "20"]);
    assert_eq!(reads.len(), 20);
    let mut matched = 0;
    let mut beats = Vec::new();
    for r in &reads {
        let d = decode(&r["regs"]);
        assert_eq!(d.map_version, 1);
        beats.push(d.heartbeat);
        if !d.pose_valid {
            continue;
        }
        let bus = poses.lock().unwrap().get(&d.pose_time_ms).copied();
        let Some(p) = bus else {
            continue; // a pose the collector's buffer dropped: nothing to compare with
        };
        assert!((d.x_mm - p.x_m * 1e3).abs() <= 0.005 + 1e-9, "{d:?} {p:?}");
        assert!((d.y_mm - p.y_m * 1e3).abs() <= 0.005 + 1e-9, "{d:?} {p:?}");
        let dyaw = (d.yaw_deg - p.yaw_rad.to_degrees() + 540.0).rem_euclid(360.0) - 180.0;
        assert!(dyaw.abs() <= 0.000_05 + 1e-9, "{d:?} {p:?}");
        assert_eq!(d.x_m_f32, p.x_m as f32);
        assert_eq!(d.state, p.state as u16);
        matched += 1;
    }
    assert!(
        matched >= 10,
        "only {matched} of 20 reads matched a bus pose"
    );
    assert!(
        beats.windows(2).filter(|w| w[1] != w[0]).count() >= 10,
        "{beats:?}"
    );

    // mbpoll, Debian's client, reads the same map (1-based references, holding registers).
    let out = Command::new("mbpoll")
        .args([
            "-m", "tcp", "-a", "1", "-t", "3", "-r", "1", "-c", "24", "-1", "-p",
        ])
        .arg(gw.port())
        .arg("127.0.0.1")
        .output()
        .expect("mbpoll runs (scripts/install-deps installs it)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let regs: Vec<u16> = text
        .lines()
        .filter_map(|l| l.trim().strip_prefix('['))
        .filter_map(|l| l.split(':').nth(1))
        .map(|v| v.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(regs.len(), 24, "{text}");
    let m = decode_pose_block(&regs.clone().try_into().unwrap(), WordOrder::HighFirst);
    assert_eq!(m.map_version, 1);
    if m.pose_valid {
        if let Some(p) = poses.lock().unwrap().get(&m.pose_time_ms) {
            assert!((m.x_mm - p.x_m * 1e3).abs() <= 0.005 + 1e-9);
        }
    }

    // The source dies: the registers say fault "no pose", never a valid pose again.
    sim.child.kill().unwrap();
    sim.child.wait().unwrap();
    let mut last = None;
    wait_until("the registers show the fault", || {
        let r = gw.client(&["poll", "1"]);
        let d = decode(&r[0]["regs"]);
        last = Some(d);
        d.state == 4 && d.fault_code == 1 && !d.pose_valid
    });
    let before = last.unwrap().heartbeat;
    for r in gw.client(&["poll", "5"]) {
        let d = decode(&r["regs"]);
        assert!(!d.pose_valid && d.state == 4 && d.fault_code == 1);
        assert_eq!(d.heartbeat, before, "the heartbeat has stopped");
    }
}

#[test]
fn exceptions_of_the_map_and_the_write_allow_list() {
    let d = domain("gwexc");
    let gw = Gateway::start(&d, "");
    let p = &gw.client(&["probe"])[0];
    assert_eq!(p["holding_0_24"], serde_json::Value::Null, "{p}");
    assert_eq!(p["input_0_24"], serde_json::Value::Null);
    assert_eq!(
        p["unit_255"],
        serde_json::Value::Null,
        "Siemens' default unit id"
    );
    assert_eq!(p["unit_7"], 0x0B);
    assert_eq!(p["unmapped_24"], 2);
    assert_eq!(p["crossing_20_10"], 2);
    assert_eq!(p["input_100"], 2);
    assert_eq!(p["command_block"], serde_json::Value::Null);
    for w in ["write_pose_block", "write_command", "write_result"] {
        assert_eq!(p[w], 1, "{w}: writes are disabled by default");
    }
    drop(gw);

    // Writes enabled, but this client is not on the allow-list: nothing changes.
    let gw = Gateway::start(&d, "writes_enabled = true\nwrite_allow = [\"127.0.0.2\"]\n");
    let r = &gw.client(&["command", "2", "5"])[0];
    assert_eq!(r["writes"][0], 1, "{r}");
    assert_eq!(r["result"], 0xFFFF, "nothing executed: {r}");
    drop(gw);

    // On the allow-list: a new sequence value executes once, however often it is written.
    let gw = Gateway::start(&d, "writes_enabled = true\nwrite_allow = [\"127.0.0.1\"]\n");
    let bus = Bus::<ipc::Service>::open(&d, "test-commands", Arc::new(MonotonicClock)).unwrap();
    let commands = bus.subscriber::<GatewayCommandTopic>().unwrap();
    wait_for_command_subscriber(&d);
    let r = &gw.client(&["command", "2", "5", "3"])[0];
    assert_eq!(r["writes"], serde_json::json!([null, null, null]), "{r}");
    assert_eq!(r["result"], 0, "delivered: {r}");
    let mut got = Vec::new();
    wait_until("the command on the bus", || {
        while let Some(m) = commands.receive().unwrap() {
            got.push(m.payload);
        }
        !got.is_empty()
    });
    let r = &gw.client(&["command", "9", "6"])[0];
    assert_eq!(r["writes"][0], 3, "an unknown command: {r}");
    assert_eq!(r["result"], 1, "{r}");
    std::thread::sleep(Duration::from_millis(50));
    while let Some(m) = commands.receive().unwrap() {
        got.push(m.payload);
    }
    assert_eq!(got.len(), 1, "executed once: {got:?}");
    assert_eq!((got[0].command, got[0].sequence), (2, 5));
}

/// One MBAP frame reading registers 0–23 (function 03), transaction `tid`.
fn read_request(tid: u16) -> Vec<u8> {
    let mut r = tid.to_be_bytes().to_vec();
    r.extend_from_slice(&[0, 0, 0, 6, 1, 3, 0, 0, 0, 24]);
    r
}

/// Whether the server closed `s` (reads end) rather than answering.
fn closed(s: &mut TcpStream) -> bool {
    s.set_read_timeout(Some(common::WATCHDOG)).unwrap();
    let mut buf = [0u8; 512];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => return true,
            Ok(_) => continue,
        }
    }
}

#[test]
fn hostile_clients_are_closed_and_counted_while_a_poller_is_served() {
    let d = domain("gwhostile");
    let gw = Gateway::start(&d, "max_clients = 40\nidle_timeout_s = 0.5\n");
    let addr = gw.addr.clone();
    let poller = std::thread::spawn(move || {
        let mut s = TcpStream::connect(&addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut answered = 0u32;
        for tid in 0..150u16 {
            s.write_all(&read_request(tid)).unwrap();
            let mut reply = [0u8; 9 + 48];
            s.read_exact(&mut reply).unwrap();
            assert_eq!(&reply[..2], &tid.to_be_bytes());
            assert_eq!(reply[7], 3, "an answer, not an exception");
            answered += 1;
            std::thread::sleep(Duration::from_millis(20));
        }
        answered
    });
    // Random bytes: the connection is closed and counted.
    let mut junk = TcpStream::connect(&gw.addr).unwrap();
    junk.write_all(b"\x00\x01\x00\x07\x00\x06\x01\x03hello, world, this is not modbus")
        .unwrap();
    assert!(closed(&mut junk));
    // A wrong MBAP length (2000 bytes announced).
    let mut long = TcpStream::connect(&gw.addr).unwrap();
    long.write_all(&[0, 1, 0, 0, 0x07, 0xD0, 1, 3, 0, 0, 0, 1])
        .unwrap();
    assert!(closed(&mut long));
    // A slowloris: half a frame, then silence. Closed by the idle timeout.
    let mut slow = TcpStream::connect(&gw.addr).unwrap();
    slow.write_all(&read_request(9)[..5]).unwrap();
    assert!(closed(&mut slow));
    // 500 connections at once: beyond max_clients they are closed at once.
    let mut crowd = Vec::new();
    for _ in 0..500 {
        if let Ok(s) = TcpStream::connect(&gw.addr) {
            crowd.push(s);
        }
    }
    // However the accepts and the idle timeouts interleave, never more than max_clients are
    // served at once, and the rest are refused.
    gw.wait_stats("the crowd is accepted or refused", |s| {
        s["connections"].as_u64().unwrap() >= 504
    });
    gw.wait_stats("the crowd is refused", |s| {
        s["refused"].as_u64().unwrap() >= 1 && s["peak_open"].as_u64().unwrap() <= 40
    });
    drop(crowd);
    assert_eq!(
        poller.join().unwrap(),
        150,
        "the poller was served throughout"
    );
    gw.wait_stats("the counters", |s| {
        s["malformed"].as_u64().unwrap() >= 2 && s["idle_closed"].as_u64().unwrap() >= 1
    });
}

/// Command 2 of the command block resets the fusion node's filter: the PLC's write reaches it
/// once through `gateway/command`.
#[test]
fn a_reset_command_reaches_the_fusion_node() {
    let d = domain("gwreset");
    let mut node = Agvloc::spawn(&d, &["fusion", "--json"]);
    let gw = Gateway::start(&d, "writes_enabled = true\nwrite_allow = [\"127.0.0.1\"]\n");
    wait_for_command_subscriber(&d);
    let r = &gw.client(&["command", "2", "41", "2"])[0];
    assert_eq!(r["result"], 0, "delivered: {r}");
    // The fusion node ends on SIGINT and prints its summary.
    let _ = Command::new("kill")
        .args(["-INT", &node.child.id().to_string()])
        .status();
    let summary = node.next_json();
    assert_eq!(summary["resets"], 1, "{summary}");
    assert!(node.wait_success());
}

/// During the target-loss scenario (no vision from 13 s to 19 s of simulation time) the PLC
/// reads tracking → dead_reckoning → lost → tracking, and "lost" is never marked valid.
#[test]
fn the_plc_sees_a_target_loss_as_its_states() {
    let d = domain("gwloss");
    let _sim = Agvloc::spawn(
        &d,
        &[
            "sim",
            "--realtime",
            "--scenario",
            "target-loss",
            "--duration",
            "600",
        ],
    );
    let gw = Gateway::start(&d, "");
    let mut states: Vec<u16> = Vec::new();
    let start = std::time::Instant::now();
    while !(states.contains(&3) && states.last() == Some(&1)) {
        assert!(
            start.elapsed() < 2 * common::WATCHDOG,
            "watchdog: states {states:?}"
        );
        for r in gw.client(&["poll", "20"]) {
            let d = decode(&r["regs"]);
            assert_eq!(d.pose_valid, d.state == 1 || d.state == 2, "{d:?}");
            if d.state == 3 {
                assert_eq!(d.fault_code, 4);
            }
            if states.last() != Some(&d.state) {
                states.push(d.state);
            }
        }
    }
    // Before the first fix the gateway may say "no pose" (4) or initialising (0).
    let from_tracking: Vec<u16> = states.iter().copied().skip_while(|s| *s != 1).collect();
    assert_eq!(from_tracking, vec![1, 2, 3, 1], "{states:?}");
}

/// Command 1 sets the pose: PLC → gateway → `gateway/command` → fusion node → `fusion/pose`
/// → gateway → PLC. Without vision the pose is dead reckoning from where the PLC put it.
#[test]
fn a_set_pose_command_comes_back_as_the_pose_the_plc_reads() {
    let d = domain("gwsetpose");
    let _node = Agvloc::spawn(&d, &["fusion"]);
    let gw = Gateway::start(
        &d,
        "writes_enabled = true\nwrite_allow = [\"127.0.0.1\"]\nstale_ms = 2000\n",
    );
    wait_for_command_subscriber(&d);
    // x = 12 345.67 mm, y = −2 000.00 mm, yaw = 90.0000°, written with function 16.
    let x = 1_234_567i32 as u32;
    let y = (-200_000i32) as u32;
    let yaw = 900_000i32 as u32;
    let regs = [
        1,
        (x >> 16) as u16,
        x as u16,
        (y >> 16) as u16,
        y as u16,
        (yaw >> 16) as u16,
        yaw as u16,
        77,
    ];
    let mut s = TcpStream::connect(&gw.addr).unwrap();
    s.set_read_timeout(Some(common::WATCHDOG)).unwrap();
    let mut req = vec![0, 1, 0, 0, 0, 7 + 16, 1, 0x10, 0, 100, 0, 8, 16];
    for r in regs {
        req.extend_from_slice(&r.to_be_bytes());
    }
    s.write_all(&req).unwrap();
    let mut reply = [0u8; 12];
    s.read_exact(&mut reply).unwrap();
    assert_eq!(reply[7], 0x10, "written: {reply:?}");
    // The node outputs on its inputs' time: a standing AGV's IMU samples from now on.
    let bus = Bus::<ipc::Service>::open(&d, "test-imu", Arc::new(MonotonicClock)).unwrap();
    let mut imu = bus
        .publisher::<agvloc_bus::topic::ImuSampleTopic>()
        .unwrap();
    let clock = MonotonicClock;
    let mut seen = None;
    wait_until("the set pose comes back", || {
        use agvloc_bus::clock::Clock;
        imu.publish(clock.now_ns(), &agvloc_bus::payload::ImuSample::default())
            .unwrap();
        let r = gw.client(&["poll", "1"]);
        let dec = decode(&r[0]["regs"]);
        seen = Some(dec);
        dec.state == 2
    });
    let dec = seen.unwrap();
    assert!(dec.pose_valid, "{dec:?}");
    assert!((dec.x_mm - 12_345.67).abs() < 0.05, "{dec:?}");
    assert!((dec.y_mm + 2_000.0).abs() < 0.05, "{dec:?}");
    assert!((dec.yaw_deg - 90.0).abs() < 0.001, "{dec:?}");
    assert!(
        (dec.sigma_x_mm - 10.0).abs() < 0.5,
        "the set pose's 10 mm: {dec:?}"
    );
}

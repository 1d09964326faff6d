//! `agvloc run --config`: the whole system against the mock devices. Every node comes up,
//! poses reach the gateway's registers; a node process killed is restarted and the supervisor
//! says so; a node that keeps failing puts the system into `fault`, which the PLC reads in the
//! registers. The configuration is refused with file:line before anything starts.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{domain, run, scratch_dir, wait_until, Agvloc};
use std::path::Path;
use std::process::{Child, Command, Stdio};

/// A running daemon, stopped with SIGTERM (as systemd stops it) when the test ends.
struct Daemon(Child, common::Watchdog);

impl Daemon {
    fn start(config: &Path, extra: &[&str]) -> Self {
        Self::start_with(config, extra, &[])
    }

    fn start_with(config: &Path, extra: &[&str], env: &[(&str, &str)]) -> Self {
        let child = Command::new(env!("CARGO_BIN_EXE_agvloc"))
            .args(["run", "--config", config.to_str().unwrap(), "--json"])
            .args(extra)
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .spawn()
            .expect("agvloc run starts");
        let w = common::Watchdog::guard(child.id());
        Self(child, w)
    }

    /// SIGTERM, then its final report.
    fn stop(mut self) -> serde_json::Value {
        let ok = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok);
        let out = std::mem::replace(&mut self.0, Command::new("true").spawn().unwrap())
            .wait_with_output()
            .unwrap();
        self.1.disarm();
        assert!(out.status.success(), "agvloc run: {:?}", out.status);
        serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let _ = self.0.wait();
        self.1.disarm();
    }
}

fn status(d: &str) -> Vec<serde_json::Value> {
    let out = run(&["--domain", d, "status", "--listen-s", "2.5", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    v["nodes"].as_array().unwrap().clone()
}

fn node<'a>(nodes: &'a [serde_json::Value], name: &str) -> Option<&'a serde_json::Value> {
    nodes.iter().find(|n| n["node"] == name)
}

fn registers(port: u16) -> Option<serde_json::Value> {
    let out = run(&[
        "gateway",
        "read",
        "--connect",
        &format!("127.0.0.1:{port}"),
        "--json",
    ]);
    out.status.success().then(|| {
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()["decoded"].clone()
    })
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Rendered frames of the target, the mock platform and IMU on pseudo-terminals, and a
/// config; returns the directory (removed when dropped), the config's path and the mocks
/// (stopped when dropped).
fn hall(
    tag: &str,
    d: &str,
    plc_port: u16,
    gateway_port: u16,
    extra: &str,
) -> (common::Scratch, std::path::PathBuf, Vec<Agvloc>) {
    let dir = scratch_dir(tag);
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for k in 0..2 {
        let out = frames.join(format!("f{k}.png"));
        let r = run(&[
            "render",
            "--view",
            "6,0",
            "--seed",
            &k.to_string(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    let (platform, imu) = (dir.join("platform"), dir.join("imu"));
    let mut mocks = vec![
        Agvloc::spawn(
            d,
            &[
                "mock",
                "platform",
                "--link",
                platform.to_str().unwrap(),
                "--json",
            ],
        ),
        Agvloc::spawn(
            d,
            &["mock", "imu", "--link", imu.to_str().unwrap(), "--json"],
        ),
    ];
    for m in &mut mocks {
        m.next_json(); // ready
    }
    mocks.push(Agvloc::spawn(
        d,
        &[
            "mock",
            "plc",
            "--to",
            &format!("udp://127.0.0.1:{plc_port}"),
            "--count",
            "100000",
            "--rate-hz",
            "10",
            "--twist",
            "0,0,0",
        ],
    ));
    // The mock PLC's default wheels (a 4.0 m × 1.6 m rectangle).
    let mut agv = String::new();
    for (name, x, y) in [
        ("FL", 2000, 800),
        ("FR", 2000, -800),
        ("RL", -2000, 800),
        ("RR", -2000, -800),
    ] {
        agv += &format!("[[wheel]]\nname = \"{name}\"\nx_mm = {x}.0\ny_mm = {y}.0\n");
    }
    std::fs::write(dir.join("agv.toml"), agv).unwrap();
    let config = dir.join("agvloc.toml");
    std::fs::write(
        &config,
        format!(
            "domain = \"{d}\"\n{extra}\n\
             [platform]\nport = \"{}\"\ntrack = false\n\
             [imu]\nport = \"{}\"\n\
             [plc]\nlisten = \"udp://127.0.0.1:{plc_port}\"\nallow_source = [\"127.0.0.1\"]\ngeometry = \"agv.toml\"\n\
             [camera]\ndevice = \"frames\"\nrate_hz = 10\nloop = true\n\
             [vision]\n\
             [fusion]\nrate_hz = 10\n\
             [gateway]\nbind = \"127.0.0.1:{gateway_port}\"\n",
            platform.display(),
            imu.display()
        ),
    )
    .unwrap();
    (dir, config, mocks)
}

/// Waits until topic `topic` is on the bus of `domain` (a subscriber just started makes it).
fn wait_for_topic(domain: &str, topic: &str) {
    wait_until(&format!("{topic} on the bus"), || {
        let out = run(&["--domain", domain, "bus", "list", "--json"]);
        let l: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        l["topics"]
            .as_array()
            .is_some_and(|t| t.iter().any(|t| t["name"].as_str() == Some(topic)))
    });
}

/// `agvloc run --config CONFIG --replay FILE --json ARGS…` on `domain`, which must succeed:
/// its report, and the names of its nodes.
fn replayed(
    domain: &str,
    config: &Path,
    file: &Path,
    args: &[&str],
) -> (serde_json::Value, Vec<String>) {
    let mut all = vec![
        "--domain",
        domain,
        "run",
        "--config",
        config.to_str().unwrap(),
        "--replay",
        file.to_str().unwrap(),
        "--json",
    ];
    all.extend(args);
    let out = run(&all);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names = r["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["node"].as_str().unwrap().to_owned())
        .collect();
    (r, names)
}

const NODES: [&str; 7] = [
    "camera", "fusion", "gateway", "imu", "platform", "plc", "vision",
];

fn segments(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .map(|r| r.flatten().map(|e| e.path()).collect())
        .unwrap_or_default();
    v.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    v.sort();
    v
}

/// The pids of the node processes of `domain` (any parent: an orphan counts too).
fn domain_node_pids(domain: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        let node = args.iter().any(|a| *a == b"--node");
        let ours = args
            .windows(2)
            .any(|w| w[0] == b"--domain" && w[1] == domain.as_bytes());
        if node && ours {
            pids.push(pid);
        }
    }
    pids
}

/// The pids of the daemon's children running node `name`.
fn node_pids(parent: u32, name: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        // pid (comm) state ppid …
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1))
            .and_then(|p| p.parse::<u32>().ok());
        let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        let runs = args
            .windows(2)
            .any(|w| w[0] == b"--node" && w[1] == name.as_bytes());
        if ppid == Some(parent) && runs {
            pids.push(pid);
        }
    }
    pids
}

#[test]
fn the_whole_system_comes_up_and_a_killed_node_is_restarted() {
    let d = domain("run");
    let (plc_port, gw_port) = (free_port(), free_port());
    let blackbox = "[blackbox]\ndir = \"bb\"\nsegment_s = 2\nframe_every = 1\n";
    let (_dir, config, _mocks) = hall("run", &d, plc_port, gw_port, blackbox);
    // systemd's side of sd_notify: a datagram socket the daemon reports to.
    let notify_path = config.parent().unwrap().join("notify.sock");
    let notify = std::os::unix::net::UnixDatagram::bind(&notify_path).unwrap();
    notify
        .set_read_timeout(Some(std::time::Duration::from_millis(100)))
        .unwrap();
    let daemon = Daemon::start_with(
        &config,
        &["--split"],
        &[
            ("NOTIFY_SOCKET", notify_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "1000000"),
        ],
    );
    let daemon_pid = daemon.0.id();
    let mut said = Vec::<String>::new();
    let listen = |said: &mut Vec<String>| {
        let mut buf = [0u8; 4096];
        while let Ok(n) = notify.recv(&mut buf) {
            said.extend(
                String::from_utf8_lossy(&buf[..n])
                    .lines()
                    .map(str::to_owned),
            );
        }
    };

    // Every node up and reporting, poses flowing into the registers.
    wait_until("every node reports ok with its rates", || {
        let s = status(&d);
        NODES.iter().all(|n| {
            node(&s, n).is_some_and(|r| {
                (r["state"] == "ok" || r["state"] == "degraded") && r["in_rate_hz"].is_number()
            })
        }) && node(&s, "fusion").is_some_and(|f| f["out_rate_hz"].as_f64() > Some(5.0))
    });
    wait_until("the PLC reads a valid tracking pose", || {
        registers(gw_port).is_some_and(|r| r["state_name"] == "tracking" && r["pose_valid"] == true)
    });
    // systemd hears READY=1 once every node is up, and the watchdog while poses flow.
    wait_until("READY=1 and WATCHDOG=1", || {
        listen(&mut said);
        said.iter().any(|l| l == "READY=1") && said.iter().any(|l| l == "WATCHDOG=1")
    });
    let ready = said.iter().position(|l| l == "READY=1").unwrap();
    assert!(
        said[ready..]
            .iter()
            .any(|l| l.starts_with("STATUS=8/8 nodes running")),
        "{said:?}"
    );
    let r = registers(gw_port).unwrap();
    // The camera 6 m in front of the target's centre, on its normal: the rotation centre's
    // pose as the vision computes it, carried through the fusion onto the wire.
    assert!(
        r["x_mm"].as_f64().unwrap().is_finite() && r["leds_used"].as_u64() > Some(5),
        "{r}"
    );

    // Kill the vision's process: the supervisor restarts it, and says so.
    let pids = node_pids(daemon_pid, "vision");
    assert_eq!(pids.len(), 1, "one vision process: {pids:?}");
    assert!(Command::new("kill")
        .args(["-KILL", &pids[0].to_string()])
        .status()
        .unwrap()
        .success());
    wait_until("a new vision process", || {
        let now = node_pids(daemon_pid, "vision");
        now.len() == 1 && now[0] != pids[0]
    });
    wait_until(
        "the supervisor counts the restart and the vision reports again",
        || {
            let s = status(&d);
            node(&s, "supervisor").is_some_and(|r| {
                r["messages_out"].as_u64() >= Some(1) && r["errors"].as_u64() >= Some(1)
            }) && node(&s, "vision").is_some_and(|r| r["state"] == "ok")
        },
    );
    wait_until("poses flow again after the restart", || {
        registers(gw_port).is_some_and(|r| r["state_name"] == "tracking")
    });

    // The black box holds the episode: segments of every topic, the restart inside. A
    // segment begun after the poses flow again holds every topic (one that spans the
    // restart may have no vision pose: a 2 s segment can lie wholly within it).
    let bb = config.parent().unwrap().join("bb");
    let before_recovery = segments(&bb);
    wait_until("two black-box segments after the recovery", || {
        segments(&bb)
            .iter()
            .filter(|p| !before_recovery.contains(p))
            .count()
            >= 2
    });

    let report = daemon.stop();
    let nodes = report["nodes"].as_array().unwrap();
    let vision = node(nodes, "vision").unwrap();
    assert_eq!(vision["restarts"], 1, "{vision}");
    let why = vision["failures"][0][1].as_str().unwrap();
    assert!(why.contains("killed by signal 9"), "{why}");
    for n in NODES {
        assert_eq!(node(nodes, n).unwrap()["state"], "finished", "{n} stopped");
    }
    assert_eq!(
        domain_node_pids(&d),
        Vec::<u32>::new(),
        "no node outlives the daemon"
    );

    let segs = segments(&bb);
    let inspect = |p: &Path| -> serde_json::Value {
        let out = run(&["inspect", p.to_str().unwrap(), "--json"]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    // The first segment opened after the recovery; it is closed, for a later one exists.
    let steady = segs
        .iter()
        .find(|p| !before_recovery.contains(p))
        .expect("a segment after the recovery");
    let i = inspect(steady);
    assert_eq!(i["end"], "complete", "{i}");
    for topic in [
        "raw/imu",
        "raw/platform",
        "raw/plc",
        "camera/frame",
        "platform/state",
        "imu/sample",
        "odometry/twist",
        "vision/pose",
        "fusion/pose",
        "health",
    ] {
        assert!(
            i["channels"][topic]["messages"].as_u64() > Some(0),
            "{topic} in {}: {i}",
            steady.display()
        );
    }

    // The supervisor's line about the killed vision is in the black box as the vision's,
    // and an export shows it in Foxglove as a `Log` of the vision (the independent reader).
    let killed = segs
        .iter()
        .find(|p| {
            let r = agvloc_record::Reader::open(p).unwrap();
            r.into_iter().any(|m| {
                let m = m.unwrap();
                m.channel.topic == "log"
                    && String::from_utf8_lossy(&m.data).contains("killed by signal 9")
            })
        })
        .expect("a black-box segment holds the vision's failure");
    let fox = killed.with_extension("foxglove.mcap");
    let out = run(&[
        "export",
        "--foxglove",
        killed.to_str().unwrap(),
        fox.to_str().unwrap(),
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let f = common::foxglove_reader(&["mcap", fox.to_str().unwrap()]);
    assert_eq!(
        f["undecodable"],
        serde_json::json!({}),
        "{}",
        f["undecodable"]
    );
    let logs = f["messages"]["/log"]["items"].as_array().unwrap();
    assert!(
        logs.iter().any(|l| l["value"]["name"] == "vision"
            && l["value"]["level"] == 4
            && l["value"]["message"]
                .as_str()
                .is_some_and(|m| m.contains("node failed") && m.contains("killed by signal 9"))),
        "{logs:?}"
    );
    std::fs::remove_file(&fox).unwrap();

    // The incident replayed through the same vision and fusion: poses again, in a domain of
    // its own; the daemon ends with the recording.
    let rd = domain("runreplay");
    let mut echo = Agvloc::spawn(
        &rd,
        &["bus", "echo", "fusion/pose", "--count", "3", "--json"],
    );
    wait_for_topic(&rd, "fusion/pose");
    let (r, names) = replayed(&rd, &config, steady, &[]);
    assert_eq!(names, ["fusion", "gateway", "replay", "vision"], "{r}");
    for n in r["nodes"].as_array().unwrap() {
        assert_eq!(
            (n["state"].as_str(), n["restarts"].as_u64()),
            (Some("finished"), Some(0)),
            "{r}"
        );
    }
    let poses = echo.next_json();
    assert_eq!(
        poses["messages"].as_array().map(Vec::len),
        Some(3),
        "{poses}"
    );
}

#[test]
fn a_node_that_keeps_failing_puts_the_system_into_fault_and_the_plc_reads_it() {
    let d = domain("runfault");
    let (plc_port, gw_port) = (free_port(), free_port());
    // Somebody else holds the PLC's port: the PLC node fails at every start.
    let _squatter = std::net::UdpSocket::bind(("127.0.0.1", plc_port)).unwrap();
    let policy =
        "[supervision]\nmax_restarts = 2\ninitial_delay_s = 0.05\nretry_in_fault_s = 600\n";
    let (_dir, config, _mocks) = hall("runfault", &d, plc_port, gw_port, policy);
    // The nodes' lines on the bus, as an integrator reads them (subscribed before the daemon
    // starts, so that every line is seen, not only `log`'s history).
    let mut echo = Agvloc::spawn(&d, &["bus", "echo", "log", "--jsonl"]);
    wait_for_topic(&d, "log");
    // A service manager that does not read: its notification queue is full before the daemon
    // starts. The daemon's notifications must not hold it up (its loop, and its stop below).
    let notify_path = config.parent().unwrap().join("notify.sock");
    let manager = std::os::unix::net::UnixDatagram::bind(&notify_path).unwrap();
    let filler = std::os::unix::net::UnixDatagram::unbound().unwrap();
    filler.connect(&notify_path).unwrap();
    filler.set_nonblocking(true).unwrap();
    let mut queued = 0;
    while filler.send(b"STATUS=filler\n").is_ok() {
        queued += 1;
        assert!(queued < 100_000, "the queue never fills");
    }
    let daemon = Daemon::start_with(
        &config,
        &[],
        &[
            ("NOTIFY_SOCKET", notify_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "1000000"),
        ],
    );
    wait_until("the supervisor reports the fault", || {
        let s = status(&d);
        node(&s, "supervisor").is_some_and(|r| r["state"] == "fault")
            && node(&s, "plc").is_some_and(|r| r["state"] == "fault" && r["last_error_code"] == 101)
    });
    // The PLC sees it: state 4 (fault), fault code 2 (the fusion node reports fault), the
    // pose not valid.
    wait_until("the registers say fault", || {
        registers(gw_port).is_some_and(|r| r["state_name"] == "fault" && r["fault_code"] == 2)
    });
    // The manager reads again: the filler, then READY=1, which the daemon kept trying to send.
    manager.set_nonblocking(true).unwrap();
    let mut said = Vec::new();
    wait_until("READY=1 once the manager reads", || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = manager.recv(&mut buf) {
            said.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
        said.iter().any(|m| m.lines().any(|l| l == "READY=1"))
    });
    assert!(
        said.len() > queued,
        "{} datagrams after {queued} fillers",
        said.len()
    );
    assert!(said[..queued].iter().all(|m| m == "STATUS=filler\n"));
    let ready = said
        .iter()
        .position(|m| m.starts_with("READY=1\n"))
        .unwrap();
    assert!(
        said[ready].contains("\nSTATUS=") && said[ready].ends_with('\n'),
        "READY with its status, newline-separated: {:?}",
        said[ready]
    );
    let r = registers(gw_port).unwrap();
    assert_eq!(r["pose_valid"], false, "{r}");
    // The supervisor's lines about the PLC node are the PLC node's, with their level and
    // reason; the daemon's own start line is the supervisor's.
    let mut lines = Vec::new();
    while !lines.iter().any(|l: &serde_json::Value| {
        l["payload"]["text"]
            .as_str()
            .is_some_and(|t| t.contains("failed too often"))
    }) {
        assert!(lines.len() < 500, "no fault line among {lines:?}");
        lines.push(echo.next_json());
    }
    let plc_lines: Vec<_> = lines
        .iter()
        .filter(|l| l["payload"]["node"] == "plc")
        .collect();
    assert!(plc_lines.len() >= 3, "{lines:?}");
    for l in &plc_lines {
        assert_eq!(l["payload"]["level"], "error", "{l}");
        let text = l["payload"]["text"].as_str().unwrap();
        assert!(
            text.starts_with("agvloc_runtime::supervisor: node failed")
                && text.contains("cannot listen"),
            "{text}"
        );
        assert!(l["header"]["t_event_ns"].as_u64() <= l["header"]["t_publish_ns"].as_u64());
    }
    assert!(
        lines.iter().any(|l| l["payload"]["node"] == "supervisor"
            && l["payload"]["level"] == "warn"
            && l["payload"]["text"]
                .as_str()
                .is_some_and(|t| t.contains("agvloc run: 7 nodes"))),
        "{lines:?}"
    );
    let report = daemon.stop();
    drop(manager);
    let plc = node(report["nodes"].as_array().unwrap(), "plc").unwrap();
    assert_eq!(plc["restarts"], 3, "{plc}");
    let why = plc["failures"][0][1].as_str().unwrap();
    assert!(why.contains("cannot listen"), "{why}");
}

#[test]
fn a_back_camera_chain_that_keeps_failing_is_its_own_fault_not_the_systems() {
    let d = domain("runbackfault");
    let (plc_port, gw_port) = (free_port(), free_port());
    // The back head is not there: its platform node fails at every start.
    let missing = scratch_dir("runbackfault-back").join("no-such-head");
    let extra = format!(
        "[supervision]\nmax_restarts = 2\ninitial_delay_s = 0.05\nretry_in_fault_s = 600\n\
         [back.platform]\nport = \"{}\"\ntrack = false\n\
         [back.camera]\ndevice = \"frames\"\nrate_hz = 10\nloop = true\n\
         [back.vision]\n\
         [fusion.back]\nrotation_centre_mm = [2830.0, 0.0]\n",
        missing.display()
    );
    let (_dir, config, _mocks) = hall("runbackfault", &d, plc_port, gw_port, &extra);
    let daemon = Daemon::start(&config, &[]);
    wait_until("the back platform is in fault", || {
        let s = status(&d);
        node(&s, "back-platform")
            .is_some_and(|r| r["state"] == "fault" && r["last_error_code"] == 101)
    });
    // The system is not: the supervisor is degraded at worst, and the PLC reads a valid
    // tracking pose from the front camera.
    wait_until("the PLC reads a valid tracking pose", || {
        registers(gw_port).is_some_and(|r| r["state_name"] == "tracking" && r["pose_valid"] == true)
    });
    let s = status(&d);
    let sup = node(&s, "supervisor").unwrap();
    assert_ne!(sup["state"], "fault", "{sup}");
    let report = daemon.stop();
    let back = node(report["nodes"].as_array().unwrap(), "back-platform").unwrap();
    assert_eq!(back["restarts"], 3, "{back}");
}

#[test]
fn a_back_camera_chain_runs_beside_the_front_one_and_both_cameras_reach_the_fusion() {
    let d = domain("run2cam");
    let (plc_port, gw_port) = (free_port(), free_port());
    // The back chain: its own mock head, the same rendered frames as its camera (the AGV stands
    // with both cameras 6 m before the target: a test of the plumbing, not of geometry), and
    // the fusion's back chain with the front one's rotation centre, so that both cameras'
    // poses agree.
    let back_dir = scratch_dir("run2cam-back");
    let back_link = back_dir.join("platform");
    let mut back_head = Agvloc::spawn(
        &d,
        &[
            "mock",
            "platform",
            "--link",
            back_link.to_str().unwrap(),
            "--json",
        ],
    );
    back_head.next_json(); // ready
    let extra = format!(
        "[back.platform]\nport = \"{}\"\ntrack = false\n\
         [back.camera]\ndevice = \"frames\"\nrate_hz = 10\nloop = true\n\
         [back.vision]\n\
         [fusion.back]\nrotation_centre_mm = [2830.0, 0.0]\n\
         [blackbox]\ndir = \"bb\"\nsegment_s = 2\nframe_every = 2\n",
        back_link.display()
    );
    let (_dir, config, _mocks) = hall("run2cam", &d, plc_port, gw_port, &extra);
    // The nodes' lines, subscribed before the daemon starts.
    let mut log = Agvloc::spawn(&d, &["bus", "echo", "log", "--jsonl"]);
    wait_for_topic(&d, "log");
    let daemon = Daemon::start(&config, &[]);
    let chains = ["back-camera", "back-platform", "back-vision"];
    wait_until("every node of both chains reports", || {
        let s = status(&d);
        NODES.iter().chain(&chains).all(|n| {
            node(&s, n).is_some_and(|r| {
                (r["state"] == "ok" || r["state"] == "degraded") && r["in_rate_hz"].is_number()
            })
        })
    });
    // Both cameras' poses on the shared vision/pose, each with its camera id …
    let mut poses = Agvloc::spawn(&d, &["bus", "echo", "vision/pose", "--jsonl"]);
    let mut cameras = std::collections::BTreeSet::new();
    for _ in 0..200 {
        cameras.insert(poses.next_json()["payload"]["camera_id"].as_u64().unwrap());
        if cameras.len() == 2 {
            break;
        }
    }
    assert_eq!(cameras, [0, 1].into(), "both cameras publish");
    drop(poses);
    // … the back head's readings on its own topic …
    let out = run(&[
        "--domain",
        &d,
        "bus",
        "echo",
        "back/platform/state",
        "--count",
        "1",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let state: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(state["topic"], "back/platform/state");
    assert!(
        state["messages"][0]["payload"]["angle_deg"].is_number(),
        "{state}"
    );
    // … and the fusion says that both contribute (its lines on `log`), the PLC reads a pose.
    let mut said = std::collections::BTreeSet::new();
    while said.len() < 2 {
        let line = log.next_json();
        let text = line["payload"]["text"].as_str().unwrap_or("").to_owned();
        for camera in [
            "camera 0 (front) contributes",
            "camera 1 (back) contributes",
        ] {
            if text.contains(camera) {
                assert_eq!(line["payload"]["node"], "fusion", "{line}");
                said.insert(camera);
            }
        }
    }
    drop(log);
    wait_until("the PLC reads a valid tracking pose", || {
        registers(gw_port).is_some_and(|r| r["state_name"] == "tracking" && r["pose_valid"] == true)
    });
    let report = daemon.stop();
    let names: Vec<_> = report["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["node"].as_str().unwrap().to_owned())
        .collect();
    for n in chains {
        assert!(names.iter().any(|m| m == n), "{n} in {names:?}");
    }
    // The black box holds the back chain's own topics, under their names.
    let bb = config.parent().unwrap().join("bb");
    let mut topics = std::collections::BTreeSet::new();
    for seg in segments(&bb) {
        // A segment cut by the stop is read as far as it goes.
        if let Ok(r) = agvloc_record::Reader::open(&seg) {
            topics.extend(
                r.into_iter()
                    .map_while(Result::ok)
                    .map(|m| m.channel.topic.clone()),
            );
        }
    }
    for t in [
        "back/camera/frame",
        "back/platform/state",
        "back/vision/blobs",
        "back/raw/platform",
    ] {
        assert!(topics.contains(t), "{t} recorded: {topics:?}");
    }
    // Replayed, the recording's back frames and head go to the back vision again: camera 1's
    // poses on vision/pose.
    // The whole ring, in real time (the visions come up while its first seconds play).
    let rd = domain("run2camreplay");
    let mut poses = Agvloc::spawn(&rd, &["bus", "echo", "vision/pose", "--jsonl"]);
    wait_for_topic(&rd, "vision/pose");
    let (r, names) = replayed(&rd, &config, &bb, &[]);
    assert_eq!(
        names,
        ["back-vision", "fusion", "gateway", "replay", "vision"],
        "{r}"
    );
    let mut cameras = std::collections::BTreeSet::new();
    while cameras.len() < 2 {
        cameras.insert(poses.next_json()["payload"]["camera_id"].as_u64().unwrap());
    }
}

#[test]
fn a_bad_configuration_is_refused_with_its_line_before_anything_starts() {
    let dir = scratch_dir("runbad");
    let config = dir.join("agvloc.toml");
    std::fs::write(
        &config,
        "[fusion]\nrate_hz = 10\n\n[camera]\ndevice = \"frames\"\nstall_s = -1\n",
    )
    .unwrap();
    let out = run(&["run", "--config", config.to_str().unwrap(), "--json"]);
    assert!(!out.status.success());
    let e: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let message = e["error"]["message"].as_str().unwrap();
    assert!(
        message.contains(&format!("{}:6:", config.display())),
        "{message}"
    );
    assert!(message.contains("stall_s"), "{message}");

    // --check: the plan, nothing started.
    std::fs::write(
        &config,
        "[fusion]\nrate_hz = 20\n[gateway]\nbind = \"127.0.0.1:1502\"\n",
    )
    .unwrap();
    let out = run(&[
        "run",
        "--config",
        config.to_str().unwrap(),
        "--check",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<_> = plan["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n["node"].clone())
        .collect();
    assert_eq!(names, ["fusion", "gateway"], "{plan}");
    assert_eq!(plan["domain"], "agvloc", "{plan}");

    // One daemon per bus domain: a second one is refused, naming the first.
    let d = domain("runtwice");
    std::fs::write(&config, format!("domain = \"{d}\"\n[fusion]\n")).unwrap();
    let first = Daemon::start(&config, &[]);
    let claim = std::env::temp_dir()
        .join("agvloc-run")
        .join(format!("{d}.json"));
    wait_until("the first daemon claims its domain", || {
        std::fs::read_to_string(&claim).is_ok_and(|t| t.contains(&first.0.id().to_string()))
    });
    let out = run(&["run", "--config", config.to_str().unwrap(), "--json"]);
    assert!(!out.status.success());
    let e: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let message = e["error"]["message"].as_str().unwrap();
    assert!(message.contains("held by another agvloc run"), "{message}");
    assert!(message.contains(&first.0.id().to_string()), "{message}");
    first.stop();
    assert_eq!(
        agvloc_runtime::claim::holder(&d),
        None,
        "the claim goes with its daemon"
    );

    // The example the docs start from is valid.
    let example = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/hall.toml");
    let out = run(&["run", "--config", example, "--check", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(plan["nodes"].as_array().unwrap().len(), 7, "{plan}");
    assert_eq!(plan["domain"], "agvloc-sim", "{plan}");
}

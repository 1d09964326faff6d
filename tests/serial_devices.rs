//! The platform and IMU drivers against their simulated devices over real pseudo-terminals:
//! every fault of the link injected, nothing invalid published on the bus, every error
//! counted; and each driver survives its device being unplugged and plugged in again.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::topic::{HealthTopic, ImuSampleTopic, PlatformStateTopic};
use agvloc_bus::{ipc, Bus};
use agvloc_imu::{ImuSettings, XbusImu};
use agvloc_mocks::imu::{ImuConfig, SimImu};
use agvloc_mocks::platform::{HeadConfig, SimHead};
use agvloc_mocks::serial_device::DeviceThread;
use agvloc_platform::{AckMode, HeadSettings, PanHead, PelcoHead};
use agvloc_serial::{SerialConfig, SerialLink};
use common::{domain, wait_until, Agvloc};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Runs `poll` while the driver runs and once more after it ends: a subscriber must connect to
/// a publisher while it is alive (iceoryx2 then keeps what it sent after it exits).
fn poll_while_running(driver: &mut Agvloc, mut poll: impl FnMut()) {
    wait_until("the driver ends", || {
        poll();
        driver.child.try_wait().unwrap().is_some()
    });
    poll();
}

/// Everything waiting on `sub`.
fn take_all<T: agvloc_bus::topic::Topic>(
    sub: &agvloc_bus::Subscriber<ipc::Service, T>,
    into: &mut Vec<agvloc_bus::Message<T::Payload>>,
) {
    while let Some(m) = sub.receive().unwrap() {
        into.push(m);
    }
}

/// The packet counters of an `imu stream --json` output, in order.
fn sample_counters(out: &serde_json::Value) -> Vec<u64> {
    out["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["counter"].as_u64().unwrap())
        .collect()
}

/// `name` in a scratch directory of its own (removed when the first is dropped).
fn port_path(name: &str) -> (common::Scratch, PathBuf) {
    let dir = common::scratch_dir(&format!("serial-{name}"));
    let path = dir.join(name);
    (dir, path)
}

#[test]
fn imu_faults_are_counted_and_only_valid_samples_are_published() {
    let d = domain("imu");
    let (_dir, link) = port_path("imu-faults");
    let link_s = link.to_str().unwrap();
    // Packets (from 0 after GoToMeasurement): 3 corrupt, 6 dropped, 9 after garbage, 12 twice,
    // 15 NaN, 18 cut short, 21 on another bus id.
    let faults = "corrupt@3,drop@6,garbage@9,duplicate@12,range@15,truncate@18,magic@21";
    let mut mock = Agvloc::spawn(
        &d,
        &[
            "mock",
            "imu",
            "--link",
            link_s,
            "--faults",
            faults,
            "--yaw-rate-dps",
            "4",
            "--json",
        ],
    );
    assert_eq!(mock.next_json()["port"], link_s);

    let bus = Bus::<ipc::Service>::open(&d, "test", Arc::new(MonotonicClock)).unwrap();
    let sub = bus.subscriber::<ImuSampleTopic>().unwrap();
    let mut driver = Agvloc::spawn(
        &d,
        &[
            "imu",
            "--port",
            link_s,
            "--rate-hz",
            "200",
            "stream",
            "--count",
            "30",
            "--publish",
            "--json",
        ],
    );
    let health_sub = bus.subscriber::<HealthTopic>().unwrap();
    let (mut on_bus, mut health) = (Vec::new(), Vec::new());
    poll_while_running(&mut driver, || {
        take_all(&sub, &mut on_bus);
        take_all(&health_sub, &mut health);
    });
    let out = driver.next_json();
    assert!(driver.wait_success());

    let counters: Vec<u64> = sample_counters(&out);
    let lost = [3u64, 6, 15, 18, 21];
    let expected: Vec<u64> = (0..35).filter(|k| !lost.contains(k)).take(30).collect();
    assert_eq!(counters, expected);
    let e = &out["errors"];
    assert_eq!(e["gaps"], 5, "{e}");
    assert_eq!(e["duplicates"], 1, "{e}");
    assert_eq!(e["invalid"], 1, "{e}");
    assert!(e["checksum"].as_u64().unwrap() >= 2, "{e}");

    // What reached the bus: the same 30 samples, every one finite, the rate the device sent.
    assert_eq!(
        on_bus
            .iter()
            .map(|m| u64::from(m.payload.counter))
            .collect::<Vec<_>>(),
        expected
    );
    for m in &on_bus {
        assert!(m.payload.yaw_rate_radps.is_finite());
        assert!((m.payload.yaw_rate_radps - 4f64.to_radians()).abs() < 1e-6);
    }
    assert!(on_bus
        .windows(2)
        .all(|w| w[1].header.t_event_ns > w[0].header.t_event_ns));
    // The node reports its health on the bus (once a second; this run is shorter than that).
    // The device is there, so the status is ok, or degraded once errors were counted (which
    // depends on how many packets the first read held: the rule is checked, not the timing).
    let first = &health.first().expect("a health report").payload;
    assert_eq!(first.node_name(), "imu");
    let expected_status = if first.errors == 0 {
        agvloc_bus::payload::HEALTH_OK
    } else {
        agvloc_bus::payload::HEALTH_DEGRADED
    };
    assert_eq!(first.status, expected_status, "{first:?}");
}

#[test]
fn platform_faults_are_counted_and_only_true_angles_are_published() {
    let d = domain("plat");
    let (_dir, link) = port_path("platform-faults");
    let link_s = link.to_str().unwrap();
    let mut mock = Agvloc::spawn(
        &d,
        &[
            "mock",
            "platform",
            "--link",
            link_s,
            "--goto-speed-dps",
            "100000",
            "--json",
        ],
    );
    mock.next_json();
    let mut goto = Agvloc::spawn(
        &d,
        &["platform", "--port", link_s, "goto", "123.45", "--json"],
    );
    let reached = goto.next_json();
    assert!(goto.wait_success());
    assert_eq!(reached["reached_deg"], 123.45);
    // The device's options after its subcommand work the same.
    let mut back = Agvloc::spawn(
        &d,
        &[
            "platform",
            "goto",
            "23.45",
            "--port",
            link_s,
            "--address",
            "1",
            "--json",
        ],
    );
    let reached = back.next_json();
    assert!(back.wait_success());
    assert_eq!(reached["reached_deg"], 23.45);
    drop(mock);

    // A head whose replies go wrong: reply 2 corrupt, 4 after garbage, 6 cut short, 8 lost,
    // 10 twice, 12 from a bad sync byte.
    let faults = "corrupt@2,garbage@4,truncate@6,drop@8,duplicate@10,magic@12";
    let mut mock = Agvloc::spawn(
        &d,
        &[
            "mock", "platform", "--link", link_s, "--no-ack", "--faults", faults, "--json",
        ],
    );
    mock.next_json();
    let bus = Bus::<ipc::Service>::open(&d, "test", Arc::new(MonotonicClock)).unwrap();
    let sub = bus.subscriber::<PlatformStateTopic>().unwrap();
    let mut monitor = Agvloc::spawn(
        &d,
        // Replies that come must never time out, however loaded the machine: 1 s.
        &[
            "platform",
            "--port",
            link_s,
            "--no-ack",
            "--reply-timeout-ms",
            "1000",
            "monitor",
            "--count",
            "12",
            "--publish",
            "--json",
        ],
    );
    let mut received = Vec::new();
    poll_while_running(&mut monitor, || take_all(&sub, &mut received));
    let states: Vec<_> = received.into_iter().map(|m| m.payload).collect();
    let out = monitor.next_json();
    assert!(monitor.wait_success());
    let readings = out["readings"].as_array().unwrap();
    assert_eq!(readings.len(), 12);
    // A fresh simulated head stands at 0°: every reading, and every published state, is 0.
    assert!(readings.iter().all(|r| r["pan_deg"] == 0.0), "{readings:?}");
    let e = &out["errors"];
    assert_eq!(e["timeouts"], 4, "corrupt, cut short, lost, bad sync: {e}");
    assert!(e["checksum"].as_u64().unwrap() >= 1, "{e}");
    assert_eq!(states.len(), 12);
    assert!(states.iter().all(|s| s.angle_deg == 0.0 && s.faults == 0));
}

#[test]
fn platform_driver_survives_unplug_and_replug() {
    let (_dir, link) = port_path("platform-replug");
    let dev = DeviceThread::spawn(
        SimHead::new(HeadConfig {
            goto_speed_dps: 1e6,
            ..Default::default()
        }),
        link,
    )
    .unwrap();
    let mut cfg = SerialConfig::new(dev.path(), 9600);
    cfg.reopen_interval = Duration::from_millis(5);
    let settings = HeadSettings {
        reply_timeout: Duration::from_millis(500),
        ack: AckMode::Always,
        ..Default::default()
    };
    let mut head = PelcoHead::new(SerialLink::open(cfg).unwrap(), settings);
    head.goto_deg(200.0).unwrap();
    // A head takes time to get there, however fast: poll until it has.
    wait_until("the head reaches 200°", || {
        head.pan_deg().unwrap() == 200.0
    });

    dev.unplug();
    wait_until("the driver notices the unplug", || {
        head.pan_deg().is_err() && !agvloc_serial::Link::connected(head.link())
    });
    dev.replug();
    let mut back = None;
    wait_until("the driver is back", || {
        back = head.pan_deg().ok();
        back.is_some()
    });
    // The head kept its position through the unplug (it is the cable that went, not the head).
    assert_eq!(back, Some(200.0));
    let link = agvloc_serial::Link::stats(head.link());
    assert_eq!((link.disconnects, link.reconnects), (1, 1));
}

#[test]
fn imu_driver_reconfigures_after_unplug_and_replug() {
    let (_dir, link) = port_path("imu-replug");
    let dev = DeviceThread::spawn(SimImu::new(ImuConfig::default()), link).unwrap();
    let mut cfg = SerialConfig::new(dev.path(), 115_200);
    cfg.reopen_interval = Duration::from_millis(5);
    let settings = ImuSettings {
        reply_timeout: Duration::from_secs(2),
        rate_hz: 200,
        ..Default::default()
    };
    let mut imu = XbusImu::new(SerialLink::open(cfg).unwrap(), settings);
    imu.start().unwrap();
    let mut got = Vec::new();
    wait_until("samples before the unplug", || {
        imu.poll(Duration::from_millis(20), &mut got).unwrap();
        got.len() >= 20
    });
    dev.unplug();
    wait_until("the driver notices", || {
        imu.poll(Duration::from_millis(20), &mut got).unwrap();
        !agvloc_serial::Link::connected(imu.link())
    });
    // The replugged device comes up in its configuration state, as after a power cycle.
    dev.with(|d| *d = SimImu::new(ImuConfig::default()));
    dev.replug();
    let before = got.len();
    wait_until("samples after the replug", || {
        imu.poll(Duration::from_millis(20), &mut got).unwrap();
        got.len() >= before + 20
    });
    assert_eq!(imu.stats().reconfigured, 1);
    let link = agvloc_serial::Link::stats(imu.link());
    assert_eq!((link.disconnects, link.reconnects), (1, 1));
    assert!(got.iter().all(|r| r.yaw_rate_radps.is_finite()));
    assert!(got
        .windows(2)
        .all(|w| w[1].t_event_ns >= w[0].t_event_ns || w[1].counter == 0));
}

/// A recording of an IMU's raw traffic (as `imu stream --publish` puts it on raw/imu) replays
/// through the real driver: the same samples, the same errors.
#[test]
fn recorded_imu_traffic_replays_through_the_driver() {
    use agvloc_bus::payload::{MsgHeader, RawHeader, DIRECTION_RX, DIRECTION_TX};
    use agvloc_bus::wire::Wire;
    use agvloc_mocks::faults::{Fault, FaultPlan};
    use agvloc_mocks::serial_device::SerialDevice;
    use agvloc_record::{Recorder, RecorderOptions};
    use std::time::Instant;

    let (_dir, file) = port_path("imu.mcap");
    let mut rec = Recorder::create(&file, RecorderOptions::default()).unwrap();
    let ch = rec
        .add_channel(&agvloc_record::bus_channel("raw/imu").unwrap())
        .unwrap();
    let mut write = |seq: u64, t_ns: u64, direction: u32, bytes: &[u8]| {
        let h = RawHeader {
            msg: MsgHeader {
                seq,
                t_event_ns: t_ns,
                t_publish_ns: t_ns,
            },
            direction,
            link: 0,
        };
        let mut data = h.to_wire();
        data.extend_from_slice(bytes);
        rec.write(ch, t_ns, t_ns, data).unwrap();
    };
    // 40 packets at 100 Hz, packet 5 corrupted; one command the driver sent is in the file too
    // (and must be ignored by the replay).
    let mut sim = SimImu::new(ImuConfig {
        start_measuring: true,
        rate_hz: 100.0,
        faults: FaultPlan::none().at(5, Fault::Corrupt),
        ..Default::default()
    });
    write(
        0,
        1_000_000_000,
        DIRECTION_TX,
        &[0xFA, 0xFF, 0x30, 0x00, 0xD1],
    );
    let t0 = Instant::now();
    let mut out = Vec::new();
    for k in 0..40u64 {
        out.clear();
        sim.tick(t0 + Duration::from_millis(10 * k), &mut out);
        write(k + 1, 1_000_000_000 + k * 10_000_000, DIRECTION_RX, &out);
    }
    rec.finish().unwrap();

    let mut driver = Agvloc::spawn(
        &domain("imurep"),
        &[
            "imu",
            "--replay",
            file.to_str().unwrap(),
            "--passive",
            "stream",
            "--json",
        ],
    );
    let out = driver.next_json();
    assert!(driver.wait_success());
    let counters: Vec<u64> = sample_counters(&out);
    assert_eq!(counters, (0..40).filter(|&k| k != 5).collect::<Vec<_>>());
    assert_eq!(out["errors"]["gaps"], 1);
    assert_eq!(out["errors"]["checksum"], 1);
}

/// Records a device's raw traffic (`agvloc record TOPIC`) while `live` runs its node against the
/// mock, then runs `replay` on the recording; returns both outputs.
fn live_and_replayed(
    tag: &str,
    mock: &[&str],
    topic: &str,
    live: &[&str],
    replay: &[&str],
) -> (serde_json::Value, serde_json::Value) {
    let d = domain(tag);
    let (_port_dir, port) = port_path(&format!("{tag}-port"));
    let (_rec_dir, rec) = port_path(&format!("{tag}.mcap"));
    let port_s = port.to_str().unwrap();
    let mut m = mock.to_vec();
    m.extend(["--link", port_s, "--json"]);
    let mut device = Agvloc::spawn(&d, &m);
    device.next_json(); // ready
    let mut recorder = Agvloc::spawn(
        &d,
        &["record", "--out", rec.to_str().unwrap(), topic, "--json"],
    );
    wait_until("the recorder subscribes", || {
        let out = common::run(&["--domain", &d, "bus", "list", "--json"]);
        let l: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_default();
        l["topics"].as_array().is_some_and(|t| {
            t.iter()
                .any(|t| t["name"].as_str().is_some_and(|n| n.contains(topic)))
        })
    });
    let mut args = vec!["--domain", d.as_str()];
    args.extend(live.iter().map(|a| if *a == "PORT" { port_s } else { a }));
    let out = common::run(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let live: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let term = std::process::Command::new("kill")
        .args(["-TERM", &recorder.child.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let recorded = recorder.next_json();
    assert!(recorder.wait_success(), "{recorded}");
    let rec_s = rec.to_str().unwrap();
    let args: Vec<&str> = replay
        .iter()
        .map(|a| if *a == "REC" { rec_s } else { a })
        .collect();
    let out = common::run(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    (live, serde_json::from_slice(&out.stdout).unwrap())
}

/// The first `n` entries of `key` in `v`.
fn first(v: &serde_json::Value, key: &str, n: usize) -> Vec<serde_json::Value> {
    let a = v[key].as_array().unwrap_or_else(|| panic!("no {key}: {v}"));
    assert!(a.len() >= n, "{} {key}, not {n}: {v}", a.len());
    a[..n].to_vec()
}

#[test]
fn the_imu_node_live_and_its_raw_traffic_replayed_give_the_same_samples_bit_for_bit() {
    let (live, replayed) = live_and_replayed(
        "imubit",
        &["mock", "imu"],
        "raw/imu",
        &[
            "imu",
            "--port",
            "PORT",
            "stream",
            "--publish",
            "--count",
            "40",
            "--json",
        ],
        &["imu", "--replay", "REC", "--passive", "stream", "--json"],
    );
    // Times, counters, angles and rates: the same numbers, to the last bit (JSON prints every
    // f64 so that it reads back exactly).
    assert_eq!(first(&live, "samples", 40), first(&replayed, "samples", 40));
}

#[test]
fn the_platform_node_live_and_its_raw_traffic_replayed_give_the_same_readings_bit_for_bit() {
    let (live, replayed) = live_and_replayed(
        "platbit",
        &["mock", "platform"],
        "raw/platform",
        &[
            "platform",
            "--port",
            "PORT",
            "monitor",
            "--publish",
            "--count",
            "15",
            "--json",
        ],
        &["platform", "--replay", "REC", "monitor", "--json"],
    );
    assert_eq!(
        first(&live, "readings", 15),
        first(&replayed, "readings", 15)
    );
}

//! `agvloc sim --record`: the simulated run as the live stack sees it on the bus. Replayed
//! into `agvloc fusion` with the flags it prints, it gives agvloc's poses of the simulator's
//! row bit for bit; the ground truth beside them is read by an independent MCAP reader.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::topic::{FusionPoseTopic, Topic};
use agvloc_bus::{ipc, Bus};
use agvloc_mocks::calibration::{calibrated_agv, Method, Procedure};
use agvloc_mocks::sensors::SensorModel;
use agvloc_mocks::sim::{kinematic_recording, run_methods, Pipelines, Scenario, AGVLOC};
use common::{domain, wait_until, Agvloc, WATCHDOG};
use std::sync::Arc;
use std::time::Instant;

/// Poses as (event ns, [x, y, yaw]).
type Poses = Vec<(u64, [f64; 3])>;

/// The `sim/agvloc` poses in a recording, and the number of messages per topic.
fn recorded_poses(path: &std::path::Path) -> (Poses, std::collections::BTreeMap<String, usize>) {
    let mut poses = Vec::new();
    let mut counts = std::collections::BTreeMap::new();
    for m in agvloc_record::Reader::open(path).unwrap() {
        let m = m.unwrap();
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
        if m.channel.topic == "sim/agvloc" {
            let (h, p) = agvloc_bus::dynamic::decode::<FusionPoseTopic>(&m.data).unwrap();
            poses.push((h.t_event_ns, [p.x_m, p.y_m, p.yaw_rad]));
        }
    }
    (poses, counts)
}

/// Runs `agvloc sim ARGS --record F --json`: its report and the `agvloc fusion` flags it
/// printed.
fn record(args: &[&str], f: &str) -> (serde_json::Value, Vec<String>) {
    let mut all = vec!["sim"];
    all.extend_from_slice(args);
    all.extend(["--record", f, "--json"]);
    let out = common::run(&all);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let flags = report["record"]["fusion_flags"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_owned())
        .collect();
    (report, flags)
}

/// Replays `f` as fast as possible into `agvloc fusion` run with `flags`, and checks that the
/// node's poses are `want`, bit for bit. Returns the node's `--json` summary.
fn replay_into_fusion(f: &str, flags: &[String], want: &Poses, tag: &str) -> serde_json::Value {
    let d = domain(tag);
    let mut replay = Agvloc::spawn(
        &d,
        &[
            "replay",
            f,
            "--speed",
            "0",
            "--wait-for-subscribers",
            "--topic",
            "odometry/twist",
            "--topic",
            "imu/sample",
            "--topic",
            "vision/pose",
            "--json",
        ],
    );
    wait_until("the replay's topics exist", || {
        Bus::<ipc::Service>::list(&d).unwrap().len() >= 3
    });
    let bus = Bus::<ipc::Service>::open(&d, "test", Arc::new(MonotonicClock)).unwrap();
    let (_created, poses) = common::lossless_pose_reader(&bus);
    let count = want.len().to_string();
    let mut args: Vec<&str> = vec!["fusion"];
    args.extend(flags.iter().map(String::as_str));
    args.extend(["--count", count.as_str(), "--lossless", "--json"]);
    let mut node = Agvloc::spawn(&d, &args);
    let mut got = Vec::new();
    let start = Instant::now();
    while got.len() < want.len() {
        assert!(start.elapsed() < WATCHDOG, "watchdog: {} poses", got.len());
        match poses.receive().unwrap() {
            Some(m) => got.push((
                m.header.t_event_ns,
                [m.payload.x_m, m.payload.y_m, m.payload.yaw_rad],
            )),
            None => std::thread::sleep(std::time::Duration::from_millis(1)),
        }
    }
    assert_eq!(&got, want, "the node's poses are the recorded row's");
    let summary = node.next_json();
    assert_eq!(summary["poses"], want.len());
    assert!(node.wait_success());
    let replayed = replay.next_json();
    assert_eq!(replayed["overflowing_topics"].as_array().unwrap().len(), 0);
    assert!(replay.wait_success());
    summary
}

#[test]
fn a_recorded_run_replayed_into_the_fusion_node_gives_agvlocs_row_bit_for_bit() {
    let dir = common::scratch_dir("sim-record");
    let file = dir.join("run.mcap");
    let f = file.to_str().unwrap();
    let (report, flags) = record(
        &[
            "--scenario",
            "paper-hard",
            "--seed",
            "2",
            "--duration",
            "12",
        ],
        f,
    );
    let (want, counts) = recorded_poses(&file);
    for t in [
        "odometry/twist",
        "imu/sample",
        "vision/pose",
        "platform/state",
        "sim/truth",
    ] {
        assert!(counts.get(t).copied().unwrap_or(0) > 10, "{t}: {counts:?}");
    }
    assert_eq!(
        report["record"]["messages"]["sim/agvloc"],
        want.len(),
        "{report}"
    );
    assert!(!file.with_extension("mcap.partial").exists());

    // The poses in the file are the simulator's agvloc row, output for output.
    let model = Scenario::PaperHard.model(&SensorModel::default(), 2);
    let agv = calibrated_agv(&model, Method::Agvloc, &Procedure::default(), 2).unwrap();
    let (rec, _) = kinematic_recording(Scenario::PaperHard, &agv, Some(12.0));
    let row = run_methods(&rec, &Pipelines::for_agv(&agv), &agv.model).outputs[AGVLOC].clone();
    assert_eq!(row.len(), want.len());
    for (o, (_, p)) in row.iter().zip(&want) {
        assert_eq!([o.pose[0], o.pose[1], o.pose[2]], *p, "at {} s", o.t_s);
    }

    // The file replayed as fast as possible into the node run with the printed flags.
    let summary = replay_into_fusion(f, &flags, &want, "sim-record");
    // One camera: no relation between chains to learn.
    assert!(summary["chain_relation"].is_null(), "{summary}");
    assert_eq!(FusionPoseTopic::NAME, "fusion/pose");

    // An independent reader (PyPI mcap) decodes the truth channel from its JSON schema.
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    truth = [json.loads(m.data) for s, c, m in r.iter_messages(topics=["sim/truth"])]
    schema = next(s for s, c, m in r.iter_messages(topics=["sim/truth"]))
print(json.dumps({"n": len(truth), "first": truth[0], "last": truth[-1],
                  "encoding": schema.encoding}))
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script, f])
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(py["encoding"], "jsonschema");
    assert_eq!(py["n"], counts["sim/truth"]);
    // The truth at the start is the AGV standing where the path begins.
    let x = py["first"]["x_m"].as_f64().unwrap();
    assert!((x - rec.truth[0].pose[0]).abs() < 1e-9, "{py}");
    let dt = py["last"]["t_ns"].as_u64().unwrap() - py["first"]["t_ns"].as_u64().unwrap();
    assert!(dt > 16_900_000_000, "{py}");
}

#[test]
fn two_cameras_on_the_long_path_recorded_and_replayed_give_agvlocs_row_bit_for_bit() {
    let dir = common::scratch_dir("sim-record-two");
    let file = dir.join("two.mcap");
    let f = file.to_str().unwrap();
    let (_, flags) = record(
        &[
            "--scenario",
            "long-path",
            "--cameras",
            "2",
            "--seed",
            "4",
            "--duration",
            "30",
        ],
        f,
    );
    // The back chain is in the printed flags, as its own calibration gave it.
    let at = flags
        .iter()
        .position(|a| a == "--back-rotation-centre-mm")
        .expect("the back chain's flags");
    let x: f64 = flags[at + 1].split(',').next().unwrap().parse().unwrap();
    assert!((x + 2830.0).abs() < 20.0, "{flags:?}");
    // The vibration grows with distance for both chains, from the standstill's 6 m, measured
    // against the seven boards' placements: the replay below checks the node does the same.
    let value = |flag: &str| -> f64 {
        let at = flags.iter().position(|a| a == flag).expect(flag);
        flags[at + 1].parse().unwrap()
    };
    assert!(
        (value("--vision-vibration-at-m") - 6.0).abs() < 0.05,
        "{flags:?}"
    );
    assert!(
        (value("--back-vision-vibration-at-m") - 6.0).abs() < 0.05,
        "{flags:?}"
    );
    assert_eq!(
        flags.iter().filter(|a| *a == "--placement").count(),
        7,
        "{flags:?}"
    );
    // Both cameras' poses are in the file, each with its camera and the target it saw.
    let mut cameras = std::collections::BTreeMap::<(u32, u32), usize>::new();
    for m in agvloc_record::Reader::open(&file).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "vision/pose" {
            let (_, p) =
                agvloc_bus::dynamic::decode::<agvloc_bus::topic::VisionPoseTopic>(&m.data).unwrap();
            *cameras.entry((p.camera_id, p.target_id)).or_default() += 1;
        }
    }
    assert!(
        cameras.keys().any(|k| k.0 == 0) && cameras.keys().any(|k| k.0 == 1),
        "{cameras:?}"
    );
    assert!(
        cameras.keys().all(|k| (1..=7).contains(&k.1)),
        "{cameras:?}"
    );
    let (want, _) = recorded_poses(&file);
    assert!(want.len() > 1000, "{}", want.len());
    let summary = replay_into_fusion(f, &flags, &want, "sim-record-two");
    // The node learnt the two chains' relation from pairs of their frames (the printed
    // --back-relation-sd is its prior), with every number finite.
    let relation = &summary["chain_relation"];
    assert!(relation["pairs"].as_u64().unwrap() > 200, "{summary}");
    for key in [
        "back_minus_front_mm",
        "sd_mm",
        "range_scale_ppm",
        "bearing_urad",
    ] {
        assert!(
            relation[key].as_array().unwrap().iter().all(|v| v.is_f64()),
            "{key}: {relation}"
        );
    }
    assert!(flags.iter().any(|a| a == "--back-relation-sd"), "{flags:?}");
}

//! The whole hall through the real wire: `agvloc mock hall` plays the simulated hall as device
//! traffic (Pelco-D and XBus on pseudo-terminals, PLC telegrams over UDP, the camera as a GigE
//! Vision device), `agvloc run` localises from it with the config the hall wrote, and an
//! independent Modbus client (pymodbus, `scripts/hall-score`) polls the register map at 10 Hz
//! like a PLC and scores every pose it read against the hall's ground truth, at the pose time
//! the registers carry.
//!
//! Inside a private network and PID namespace (the camera's discovery broadcasts never leave
//! it; every process ends with the namespace).
#![cfg(feature = "aravis")]
// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{in_namespace, json_file, scratch_dir};

#[test]
fn the_plc_reads_the_pose_of_the_simulated_hall_through_every_wire() {
    let dir = scratch_dir("hall");
    let score = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/hall-score");
    in_namespace(
        &dir,
        "hall",
        &format!(
            r#"
S='{score}'
"$A" mock hall --json --seed 2 --duration-s 40 --dir dev --write-config agvloc.toml \
    --truth truth.csv --blackbox bb --plc-to 127.0.0.1:30111 --gateway-bind 127.0.0.1:1512 \
    --domain "$D" > hall.jsonl 2> hall.err &
H=$!
ready hall.jsonl
head -1 hall.jsonl > ready.json
T0=$(python3 -c "import json; print(json.load(open('ready.json'))['t0_ms'])")
"$A" run --config agvloc.toml --json > run.json 2> run.err &
R=$!
python3 "$S" --port 1512 --truth truth.csv --t0-ms "$T0" --duration-s 40 --from-s 10 \
    --reads reads.csv > score.json 2> score.err
wait $H
tail -1 hall.jsonl > played.json
kill -TERM $R
wait $R || true
"#
        ),
    );
    let played = json_file(&dir, "played.json");
    // Every telegram of the 40 s went out (10 Hz), and the camera streamed.
    assert_eq!(played["telegrams"], 400, "{played}");
    assert!(played["frames"].as_u64().unwrap() > 200, "{played}");
    let s = json_file(&dir, "score.json");
    // A PLC polling at 10 Hz for the 30 s after settling: valid poses, every one of them
    // scored against the truth at its pose time.
    let scored = s["scored"].as_u64().unwrap();
    assert!(scored >= 250, "{s}");
    let availability = s["availability"].as_f64().unwrap();
    assert!(availability >= 0.95, "availability {availability}: {s}");
    // No valid pose beyond the 5 cm a valid pose is bounded by (docs/fusion.md), and the
    // track close to the truth: centimetre-level or better over the whole path.
    let max = s["position_max_mm"].as_f64().unwrap();
    assert!(max < 50.0, "a valid pose {max} mm off: {s}");
    let rmse = s["position_rmse_mm"].as_f64().unwrap();
    assert!(rmse < 20.0, "RMSE {rmse} mm: {s}");
    // The PLC saw the system tracking after its start.
    let states: Vec<&str> = s["states"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["state"].as_str().unwrap())
        .collect();
    assert!(states.contains(&"tracking"), "{states:?}");
    // The daemon ran every node without a failure, and its black box recorded.
    let run = json_file(&dir, "run.json");
    for n in run["nodes"].as_array().unwrap() {
        assert_eq!(n["restarts"], 0, "{n}");
    }
    let segments = std::fs::read_dir(dir.join("bb")).unwrap().count();
    assert!(segments >= 1, "no black-box segment");
    println!(
        "hall seed 2: RMSE {rmse:.2} mm, max {max:.2} mm, availability {availability:.3}, latency {}",
        s["latency_ms"]
    );
}

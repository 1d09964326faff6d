//! The camera path through real GigE Vision (GVCP/GVSP over loopback): Aravis's own fake camera
//! (`arv-fake-gv-camera-0.8`) and agvloc's mock camera (Aravis's fake device showing the
//! rendered LED target), read by `agvloc camera` through libaravis, published on the bus and
//! located by `agvloc vision`.
//!
//! Everything runs inside a private network namespace (GVCP discovery broadcasts never leave
//! it) that is also a private PID namespace: when the script's shell ends, however it ends, the
//! kernel stops every process it started. If the namespace cannot be made, the test fails
//! saying why.
#![cfg(feature = "aravis")]
// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{in_namespace, json_file, scratch_dir};

#[test]
fn aravis_fake_camera_grabs_complete_frames_and_the_stream_survives_a_restart() {
    let dir = scratch_dir("camera-fake");
    in_namespace(
        &dir,
        "camfake",
        r#"
arv-fake-gv-camera-0.8 -i 127.0.0.1 > fake1.log 2>&1 &
F=$!
found=no
for _ in $(seq 100); do "$A" camera list --json > list.json; if grep -q Aravis-Fake list.json; then found=yes; break; fi; sleep 0.2; done
[ "$found" = yes ] || { echo "the fake camera was never discovered" >&2; exit 1; }
"$A" camera grab --device 127.0.0.1 --count 20 --json > grab.json
"$A" --domain "$D" camera stream --device 127.0.0.1 --publish --stall-s 1 --json > stream.json 2> stream.err &
S=$!
"$A" --domain "$D" bus echo camera/frame --count 5 --json > before.json
kill "$F"; wait "$F" || true
# The stream finds the camera gone (no frame for 1 s), reopens it with backoff meanwhile.
arv-fake-gv-camera-0.8 -i 127.0.0.1 > fake2.log 2>&1 &
"$A" --domain "$D" bus echo camera/frame --count 5 --json > after.json
kill -INT "$S"; wait "$S"
"#,
    );
    let grab = json_file(&dir, "grab.json");
    assert_eq!(grab["frames"], 20, "{grab}");
    assert_eq!(grab["pixel_format"], "Mono8");
    assert!(grab["width"].as_u64().unwrap() > 0);
    let list = json_file(&dir, "list.json");
    assert!(list["cameras"][0]["id"]
        .as_str()
        .unwrap()
        .starts_with("Aravis-Fake"));

    let ids = |name: &str| -> Vec<u64> {
        let v = json_file(&dir, name);
        v["messages"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: {v}"))
            .iter()
            .map(|m| m["payload"]["camera_frame_id"].as_u64().unwrap())
            .collect()
    };
    let (before, after) = (ids("before.json"), ids("after.json"));
    assert_eq!((before.len(), after.len()), (5, 5));
    // The restarted camera counts its frames from 1 again: these are its frames (the first
    // might still be one the old camera sent before it was killed).
    assert!(
        after[1..].iter().max() < before.iter().min(),
        "before {before:?}, after {after:?}"
    );
    let stream = json_file(&dir, "stream.json");
    let c = &stream["counters"];
    assert!(c["reopens"].as_u64().unwrap() >= 1, "{stream}");
    assert!(c["published"].as_u64().unwrap() >= 10, "{stream}");
    // Published straight from the stream's buffers: no copy.
    assert_eq!(c["zero_copy"], c["published"], "{stream}");
}

#[test]
fn mock_camera_through_gige_vision_gives_the_rendered_pose() {
    let dir = scratch_dir("camera-mock");
    in_namespace(
        &dir,
        "cammock",
        r#"
"$A" mock camera --view 4,8 --json > mock.json 2> mock.err &
ready mock.json
"$A" mock platform --link "$PWD/head" --json > head.json 2> head.err &
ready head.json
"$A" --domain "$D" platform --port "$PWD/head" monitor --publish > /dev/null 2> platform.err &
"$A" --domain "$D" camera stream --device 127.0.0.1 --publish --timestamp-latch end --json > stream.json 2> stream.err &
S=$!
"$A" --domain "$D" vision --json > vision.json 2> vision.err &
V=$!
"$A" --domain "$D" bus echo vision/pose --count 20 --json > poses.json
kill -INT "$V" "$S"; wait "$V" "$S"
"#,
    );
    let mock = json_file(&dir, "mock.json");
    let truth = &mock["views"][0];
    let (tx, ty, tyaw) = (
        truth["x_m"].as_f64().unwrap(),
        truth["y_m"].as_f64().unwrap(),
        truth["yaw_rad"].as_f64().unwrap(),
    );
    let poses = json_file(&dir, "poses.json");
    let msgs = poses["messages"].as_array().unwrap();
    assert_eq!(msgs.len(), 20);
    let mut errs = Vec::new();
    for m in msgs {
        let p = &m["payload"];
        let (x, y, yaw) = (
            p["x_m"].as_f64().unwrap(),
            p["y_m"].as_f64().unwrap(),
            p["yaw_rad"].as_f64().unwrap(),
        );
        let e = ((x - tx).powi(2) + (y - ty).powi(2)).sqrt();
        errs.push(e);
        // The platform (the mock head) reads 0°: the AGV's yaw is the optical axis's.
        let dyaw = (yaw - tyaw + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        assert!(dyaw.abs() < 1e-3, "yaw off by {dyaw} rad: {p}");
        assert_eq!(p["leds_used"], 16, "{p}");
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let worst = errs.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "vision/pose against the rendered truth: mean {:.3} mm, worst {:.3} mm",
        mean * 1e3,
        worst * 1e3
    );
    assert!(
        worst < 1e-3,
        "every pose within 1 mm of the truth: worst {worst} m ({errs:?})"
    );
    let stream = json_file(&dir, "stream.json");
    assert_eq!(
        stream["counters"]["zero_copy"], stream["counters"]["published"],
        "{stream}"
    );
}

#[test]
fn exposure_control_and_the_sensor_window_follow_the_target() {
    let dir = scratch_dir("camera-control");
    // At 3.5 m the LEDs are 8× brighter than at 10 m, where the reference exposure puts them
    // just below saturation: at the reference exposure they saturate.
    in_namespace(
        &dir,
        "camctl",
        r#"
"$A" mock camera --view 3.5,5 --bright-at-m 10 --json > mock.json 2> mock.err &
ready mock.json
"$A" mock platform --link "$PWD/head" --json > head.json 2> head.err &
ready head.json
"$A" --domain "$D" platform --port "$PWD/head" monitor --publish > /dev/null 2> platform.err &
"$A" --domain "$D" camera stream --device 127.0.0.1 --publish --timestamp-latch end --exposure-control --follow-window 800x600 --json > stream.json 2> stream.err &
S=$!
"$A" --domain "$D" vision --json > vision.json 2> vision.err &
V=$!
"$A" --domain "$D" bus echo vision/pose --count 60 --json > poses.json
"$A" --domain "$D" bus echo camera/frame --count 3 --json > frames.json
kill -INT "$V" "$S"; wait "$V" "$S"
"#,
    );
    let stream = json_file(&dir, "stream.json");
    let c = &stream["counters"];
    assert!(c["saturated_frames"].as_u64().unwrap() >= 1, "{stream}");
    assert!(c["exposure_changes"].as_u64().unwrap() >= 1, "{stream}");
    // The brightest LED (≈ 249 DN × 8 at 2000 µs) lands in 143–214 DN at 140–211 µs.
    let e = stream["exposure_us"].as_f64().unwrap();
    assert!((120.0..=230.0).contains(&e), "exposure {e} µs: {stream}");
    // The window closed in on the target and the frames are read from it.
    assert!(c["window_changes"].as_u64().unwrap() >= 1, "{stream}");
    let frames = json_file(&dir, "frames.json");
    for f in frames["messages"].as_array().unwrap() {
        let p = &f["payload"];
        assert!(p["width"].as_u64().unwrap() < 2560, "{p}");
        assert!(p["offset_x_px"].as_u64().unwrap() > 0, "{p}");
        assert!(p["max_byte"].as_u64().unwrap() < 255, "not saturated: {p}");
    }
    // Once settled, the poses from windowed, well-exposed frames are where the camera is.
    let mock = json_file(&dir, "mock.json");
    let truth = &mock["views"][0];
    let (tx, ty) = (
        truth["x_m"].as_f64().unwrap(),
        truth["y_m"].as_f64().unwrap(),
    );
    let poses = json_file(&dir, "poses.json");
    let msgs = poses["messages"].as_array().unwrap();
    for m in &msgs[msgs.len() - 10..] {
        let p = &m["payload"];
        let err = ((p["x_m"].as_f64().unwrap() - tx).powi(2)
            + (p["y_m"].as_f64().unwrap() - ty).powi(2))
        .sqrt();
        assert!(err < 1e-3, "{err} m: {p}");
    }
}

#[test]
fn lost_packets_make_frames_incomplete_and_only_complete_ones_come_out() {
    let dir = scratch_dir("camera-loss");
    // 1 packet in 2000 lost, about 2 of a full frame's 3750 packets of 1400 bytes: most frames
    // are incomplete (Aravis's fake device does not resend), and five complete ones come
    // before any incomplete one with a chance of 0.15⁵ ≈ 1e-4.
    in_namespace(
        &dir,
        "camloss",
        r#"
"$A" mock camera --view 5,10 --lost-packets 0.0005 --json > mock.json 2> mock.err &
ready mock.json
"$A" camera grab --device 127.0.0.1 --packet-size 1400 --count 5 --out "$PWD/grab" --json > grab.json
"$A" locate --image grab/frame-000001.png --json > locate1.json
"$A" locate --image grab/frame-000005.png --json > locate5.json
"#,
    );
    let grab = json_file(&dir, "grab.json");
    assert_eq!(grab["frames"], 5, "{grab}");
    assert!(grab["incomplete"].as_u64().unwrap() >= 1, "{grab}");
    let times = std::fs::read_to_string(dir.join("grab/times.csv")).unwrap();
    assert_eq!(times.lines().count(), 6, "{times}");
    // The frames handed out are whole: the target is found in them where the camera is.
    let mock = json_file(&dir, "mock.json");
    let truth = &mock["views"][0];
    for name in ["locate1.json", "locate5.json"] {
        let l = json_file(&dir, name);
        assert_eq!(l["matched"], 16, "{name}: {l}");
        let c = &l["camera_in_world"];
        let dx = c["x_mm"].as_f64().unwrap() - truth["x_m"].as_f64().unwrap() * 1e3;
        let dy = c["y_mm"].as_f64().unwrap() - truth["y_m"].as_f64().unwrap() * 1e3;
        assert!(dx.hypot(dy) < 1.0, "{name}: {dx} {dy} mm");
    }
}

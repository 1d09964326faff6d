//! `agvloc view` and `agvloc export --foxglove`, checked by readers that know nothing of
//! agvloc: `tests/python/foxglove_reader.py` decodes with Foxglove's published protobuf
//! schemas (`foxglove-schemas-protobuf`), the PyPI `mcap` reader, and a plain `websockets`
//! client speaking the Foxglove WebSocket protocol. The truths are independent too: the
//! recording's own messages, the bus as `agvloc bus echo` prints it, the renderer's LED pixels.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::payload::{FrameHeader, MsgHeader, PlatformState, PIXEL_FORMAT_MONO8};
use agvloc_bus::topic::{CameraFrameTopic, Chain, SliceTopic};
use agvloc_bus::wire::Wire;
use agvloc_record::{bus_channel, Reader, Recorder, RecorderOptions};
use common::{foxglove_reader as reader, run, scratch_dir, Agvloc};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};

/// `agvloc ARGS…`, which must succeed (its stderr says why not).
fn run_ok(args: &[&str]) -> std::process::Output {
    let out = run(args);
    assert!(
        out.status.success(),
        "agvloc {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// [`export`] with no extra flags, which must succeed.
fn export_ok(input: &Path, output: &Path) -> std::process::Output {
    let out = export(input, output, &[]);
    assert!(
        out.status.success(),
        "export {}: {}",
        input.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The annotation (a decoded circle or text) whose position is nearest (x, y).
fn nearest(annotations: &[Value], x: f64, y: f64) -> &Value {
    let d = |a: &Value| {
        (a["position"]["x"].as_f64().unwrap() - x).hypot(a["position"]["y"].as_f64().unwrap() - y)
    };
    annotations
        .iter()
        .min_by(|a, b| d(a).total_cmp(&d(b)))
        .expect("an annotation")
}

/// `agvloc export --foxglove INPUT OUTPUT --json EXTRA…`.
fn export(input: &Path, output: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "export",
        "--foxglove",
        input.to_str().unwrap(),
        output.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn items<'a>(j: &'a Value, topic: &str) -> &'a Vec<Value> {
    j["messages"][topic]["items"]
        .as_array()
        .unwrap_or_else(|| panic!("no {topic} in {:?}", j["channels"]))
}

/// Yaw from a quaternion about z.
fn yaw(q: &Value) -> f64 {
    let (z, w) = (q["z"].as_f64().unwrap(), q["w"].as_f64().unwrap());
    2.0 * z.atan2(w)
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r == -std::f64::consts::PI {
        std::f64::consts::PI
    } else {
        r
    }
}

/// Everything decodes, nothing is non-finite, every JSON field is in its schema.
fn assert_clean(j: &Value) {
    for key in ["undecodable", "non_finite", "off_schema"] {
        assert_eq!(j[key], serde_json::json!({}), "{key}: {}", j[key]);
    }
}

#[test]
fn an_exported_simulation_decodes_completely_and_carries_the_recordings_poses_and_truth() {
    let dir = scratch_dir("export-sim");
    let rec = dir.join("run.mcap");
    let fox = dir.join("fox.mcap");
    run_ok(&[
        "sim",
        "--scenario",
        "paper-kinematic",
        "--seed",
        "2",
        "--duration",
        "20",
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ]);
    let out = export_ok(&rec, &fox);
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["input_end"], "complete");
    assert!(
        !dir.join("fox.mcap.partial").exists(),
        "the partial file was renamed"
    );

    // The recording as agvloc wrote it, read with agvloc's reader.
    let mut agvloc_poses = Vec::new();
    let mut truth_n = 0;
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    for m in Reader::open(&rec).unwrap() {
        let m = m.unwrap();
        *counts.entry(m.channel.topic.clone()).or_default() += 1;
        match m.channel.topic.as_str() {
            "sim/agvloc" => {
                let (h, p) =
                    agvloc_bus::dynamic::decode::<agvloc_bus::topic::FusionPoseTopic>(&m.data)
                        .unwrap();
                if p.is_valid() {
                    agvloc_poses.push((h, p));
                }
            }
            "sim/truth" => truth_n += 1,
            _ => {}
        }
    }
    assert_eq!(summary["messages_read"], counts.values().sum::<u64>());

    let j = reader(&["mcap", fox.to_str().unwrap()]);
    assert_clean(&j);
    let schema = |t: &str| {
        j["channels"][t]["schemaName"]
            .as_str()
            .unwrap_or("")
            .to_owned()
    };
    for (topic, name) in [
        ("/fusion/pose", "foxglove.PoseInFrame"),
        ("/vision/pose", "foxglove.PoseInFrame"),
        ("/truth/pose", "foxglove.PoseInFrame"),
        ("/fusion/trajectory", "foxglove.PosesInFrame"),
        ("/truth/trajectory", "foxglove.PosesInFrame"),
        ("/tf", "foxglove.FrameTransforms"),
        ("/scene", "foxglove.SceneUpdate"),
        ("/covariance", "foxglove.SceneUpdate"),
        ("/log", "foxglove.Log"),
        ("/fusion/stats", "agvloc.view.FusionStats"),
        ("/vision/stats", "agvloc.view.VisionStats"),
        ("/platform/stats", "agvloc.view.PlatformStats"),
        ("/rates", "agvloc.view.Rates"),
    ] {
        assert_eq!(schema(topic), name, "{topic}");
    }

    // Every valid pose of the run, unchanged, at its event time (an export keeps the clock).
    let poses = items(&j, "/fusion/pose");
    assert_eq!(poses.len(), agvloc_poses.len());
    for (got, (h, p)) in poses.iter().zip(&agvloc_poses) {
        let v = &got["value"];
        assert_eq!(v["timestamp"].as_u64().unwrap(), h.t_event_ns);
        assert_eq!(got["log_time_ns"].as_u64().unwrap(), h.t_publish_ns);
        assert_eq!(v["frame_id"], "world");
        assert_eq!(v["pose"]["position"]["x"].as_f64().unwrap(), p.x_m);
        assert_eq!(v["pose"]["position"]["y"].as_f64().unwrap(), p.y_m);
        assert!(wrap(yaw(&v["pose"]["orientation"]) - p.yaw_rad).abs() < 1e-12);
    }
    assert_eq!(items(&j, "/truth/pose").len(), truth_n);

    // The stats' error is the pose minus the truth at the pose's time, as a reader computes
    // it from the decoded truth (linear between its 10 ms samples).
    let truth: Vec<(u64, f64, f64)> = items(&j, "/truth/pose")
        .iter()
        .map(|m| {
            let v = &m["value"];
            (
                v["timestamp"].as_u64().unwrap(),
                v["pose"]["position"]["x"].as_f64().unwrap(),
                v["pose"]["position"]["y"].as_f64().unwrap(),
            )
        })
        .collect();
    let stats = items(&j, "/fusion/stats");
    let mut checked = 0;
    for s in stats {
        let v = &s["value"];
        let (Some(ex), Some(t)) = (v["error_x_mm"].as_f64(), v["t_event_ns"].as_u64()) else {
            continue;
        };
        let i = truth.partition_point(|p| p.0 < t);
        let (t1, x1, _) = truth[i];
        let (t0, x0, _) = if t1 == t { truth[i] } else { truth[i - 1] };
        let a = if t1 == t0 {
            0.0
        } else {
            (t - t0) as f64 / (t1 - t0) as f64
        };
        let want = (v["x_m"].as_f64().unwrap() - (x0 + a * (x1 - x0))) * 1e3;
        assert!((ex - want).abs() < 1e-6, "error_x_mm {ex} vs {want}");
        checked += 1;
    }
    assert!(
        checked * 10 >= stats.len() * 9,
        "{checked} of {} stats have an error",
        stats.len()
    );

    // The scene: the AGV's outline (5660 × 1835 mm) and the target's 16 LEDs.
    let scene = &items(&j, "/scene")[0]["value"]["entities"];
    let entity = |id: &str| {
        scene
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["id"] == id)
            .cloned()
            .unwrap()
    };
    let agv = entity("agv");
    assert_eq!(agv["frame_id"], "agv");
    assert_eq!(agv["cubes"][0]["size"]["x"].as_f64().unwrap(), 5.660);
    assert_eq!(agv["cubes"][0]["size"]["y"].as_f64().unwrap(), 1.835);
    assert_eq!(entity("target")["spheres"].as_array().unwrap().len(), 16);
    assert_eq!(entity("field_of_view")["frame_id"], "camera");
    // The transforms reach the camera; the log says the fusion's state.
    let frames: Vec<String> = items(&j, "/tf")
        .iter()
        .flat_map(|m| m["value"]["transforms"].as_array().unwrap().clone())
        .map(|t| {
            format!(
                "{}>{}",
                t["parent_frame_id"].as_str().unwrap(),
                t["child_frame_id"].as_str().unwrap()
            )
        })
        .collect();
    for f in ["world>agv", "agv>platform", "platform>camera"] {
        assert!(frames.iter().any(|x| x == f), "{f} missing");
    }
    let log = items(&j, "/log");
    assert!(
        log.iter().any(|m| m["value"]["name"] == "fusion"
            && m["value"]["message"]
                .as_str()
                .unwrap()
                .starts_with("state tracking")),
        "{log:?}"
    );
}

#[test]
fn an_exported_frame_shows_its_blobs_with_the_led_ids_the_renderer_drew() {
    let dir = scratch_dir("export-frame");
    exported_frame(&dir, Chain::Front, &[]);
}

/// With a back camera chain in the config (`[back.vision]`, `[fusion.back]`), the back
/// camera's frames are shown as the front one's are, on `/back/camera/…`, and its platform
/// turns its own frames at its own rotation centre.
#[test]
fn a_back_cameras_frame_and_platform_are_exported_on_channels_of_their_own() {
    let dir = scratch_dir("export-back");
    let config = dir.join("agvloc.toml");
    std::fs::write(
        &config,
        "[vision]\n[back.vision]\n[fusion]\nrotation_centre_mm = [2830.0, 0.0]\n\
         [fusion.back]\nrotation_centre_mm = [-2830.0, 15.0]\n",
    )
    .unwrap();
    let j = exported_frame(&dir, Chain::Back, &["--config", config.to_str().unwrap()]);
    // The back head at 180°: its platform 2.83 m behind the control centre, turned about.
    let tf: Vec<&Value> = items(&j, "/tf")
        .iter()
        .flat_map(|m| m["value"]["transforms"].as_array().unwrap())
        .collect();
    let back = tf
        .iter()
        .find(|t| t["parent_frame_id"] == "agv" && t["child_frame_id"] == "back_platform")
        .unwrap_or_else(|| panic!("agv → back_platform: {tf:?}"));
    assert!(
        (back["translation"]["x"].as_f64().unwrap() + 2.83).abs() < 1e-9,
        "{back}"
    );
    assert!(
        (back["translation"]["y"].as_f64().unwrap() - 0.015).abs() < 1e-9,
        "{back}"
    );
    assert!(
        wrap(yaw(&back["rotation"]) - std::f64::consts::PI).abs() < 1e-9,
        "{back}"
    );
    assert!(tf
        .iter()
        .any(|t| t["parent_frame_id"] == "back_platform" && t["child_frame_id"] == "back_camera"));
    assert!(
        !tf.iter().any(|t| t["child_frame_id"] == "platform"),
        "no front head in it"
    );
    let stats = &items(&j, "/back/platform/stats")[0]["value"];
    assert_eq!(stats["angle_deg"], 180.0);
    assert!(
        j["messages"].get("/camera/image").is_none(),
        "no front frame in it"
    );
}

/// A rendered frame on `chain`'s `camera/frame`, with its platform's state at 180° (the back
/// chain's), exported with `export_args`: every LED the renderer drew is annotated on the
/// chain's image. The reader's JSON.
fn exported_frame(dir: &Path, chain: Chain, export_args: &[&str]) -> Value {
    let prefix = match chain {
        Chain::Front => "",
        Chain::Back => "/back",
    };
    let png = dir.join("frame.png");
    let out = run_ok(&[
        "render",
        "--view",
        "6,20,5",
        "--out",
        png.to_str().unwrap(),
        "--json",
    ]);
    let truth: Value = serde_json::from_slice(&out.stdout).unwrap();
    let img = image::open(&png).unwrap().to_luma8();
    let (w, h) = img.dimensions();

    // A recording with that frame on camera/frame, as the camera node publishes it.
    let rec = dir.join("frame.mcap");
    let mut r = Recorder::create(&rec, RecorderOptions::default()).unwrap();
    let ch = r
        .add_channel(&bus_channel(chain.topic(CameraFrameTopic::NAME)).unwrap())
        .unwrap();
    if chain == Chain::Back {
        let state = r
            .add_channel(&bus_channel("back/platform/state").unwrap())
            .unwrap();
        let h = MsgHeader {
            seq: 0,
            t_event_ns: 990_000_000,
            t_publish_ns: 995_000_000,
        };
        let mut bytes = h.to_wire();
        bytes.extend(
            PlatformState {
                angle_deg: 180.0,
                ..Default::default()
            }
            .to_wire(),
        );
        r.write(state, 995_000_000, 995_000_000, bytes).unwrap();
    }
    let header = FrameHeader {
        msg: MsgHeader {
            seq: 0,
            t_event_ns: 1_000_000_000,
            t_publish_ns: 1_030_000_000,
        },
        width: w,
        height: h,
        pixel_format: PIXEL_FORMAT_MONO8,
        exposure_us: 2000.0,
        ..Default::default()
    };
    let mut bytes = header.to_wire();
    bytes.extend_from_slice(img.as_raw());
    r.write(ch, 1_030_000_000, 1_030_000_000, bytes).unwrap();
    r.finish().unwrap();

    let fox = dir.join("fox.mcap");
    let out = export(&rec, &fox, export_args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["scene"]["images"], 1);

    let j = reader(&["mcap", fox.to_str().unwrap()]);
    assert_clean(&j);
    let image = &items(&j, &format!("{prefix}/camera/image"))[0]["value"];
    let camera_frame = match chain {
        Chain::Front => "camera",
        Chain::Back => "back_camera",
    };
    assert_eq!(
        image["frame_id"], camera_frame,
        "in its chain's camera frame"
    );
    assert_eq!(image["format"], "jpeg");
    assert_eq!(
        image["data"]["head"].as_str().unwrap()[..4],
        *"ffd8",
        "a JPEG"
    );
    assert_eq!(image["timestamp"].as_u64().unwrap(), 1_000_000_000);
    // 2560 × 2048 shrunk by 4 to fit 640 px; the calibration says so.
    let cal = &items(&j, &format!("{prefix}/camera/calibration"))[0]["value"];
    assert_eq!(cal["frame_id"], camera_frame);
    assert_eq!(
        (cal["width"].as_u64(), cal["height"].as_u64()),
        (Some(640), Some(512))
    );
    let f = 4.0;
    assert!(
        (cal["K"][0].as_f64().unwrap() - truth["camera"]["fx"].as_f64().unwrap() / f).abs() < 1e-9
    );

    // Every LED the renderer drew has a green circle at its pixel (in the small image) and its
    // id beside it.
    let ann = &items(&j, &format!("{prefix}/camera/annotations"))[0]["value"];
    let circles = ann["circles"].as_array().unwrap();
    let texts = ann["texts"].as_array().unwrap();
    let leds = truth["leds"].as_array().unwrap();
    assert_eq!(leds.len(), 16, "the renderer drew every LED");
    assert_eq!(circles.len(), leds.len());
    assert_eq!(texts.len(), leds.len(), "every blob matched to an LED");
    for led in leds {
        // Foxglove's annotation coordinates: the origin at the top-left corner of the
        // top-left pixel (the renderer's pixel centres are at integers).
        let small = |k: &str| (led[k].as_f64().unwrap() + 0.5) / f;
        let (u, v) = (small("u"), small("v"));
        let c = nearest(circles, u, v);
        let (cx, cy) = (
            c["position"]["x"].as_f64().unwrap(),
            c["position"]["y"].as_f64().unwrap(),
        );
        assert!(
            (cx - u).hypot(cy - v) < 0.1,
            "LED {} at ({u}, {v}), circle at ({cx}, {cy})",
            led["id"]
        );
        assert!(
            c["outline_color"]["g"].as_f64().unwrap() > 0.5,
            "matched: green"
        );
        let label = nearest(texts, cx, cy);
        assert_eq!(
            label["text"],
            led["id"].to_string(),
            "the id beside LED {}",
            led["id"]
        );
    }
    j
}

#[test]
fn an_export_refuses_what_it_cannot_read_and_never_leaves_a_file_behind() {
    let dir = scratch_dir("export-bad");
    let bad = dir.join("not.mcap");
    std::fs::write(&bad, b"this is not an MCAP file").unwrap();
    let out_path = dir.join("out.mcap");
    let out = export(&bad, &out_path, &[]);
    assert!(!out.status.success());
    let e: Value = serde_json::from_slice(&out.stdout).expect("a JSON error");
    assert!(
        e["error"]["message"].as_str().unwrap().contains("not.mcap"),
        "{e}"
    );
    assert!(!out_path.exists() && !dir.join("out.mcap.partial").exists());
    // Its own input as output: refused before anything is written.
    let rec = dir.join("run.mcap");
    let o = run(&[
        "sim",
        "--scenario",
        "paper-kinematic",
        "--duration",
        "2",
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let before = std::fs::read(&rec).unwrap();
    let out = export(&rec, &rec, &[]);
    assert!(!out.status.success());
    assert_eq!(
        std::fs::read(&rec).unwrap(),
        before,
        "the recording is untouched"
    );
    // A recording named like the export's temporary file (a `sim --record` killed half-way
    // leaves `run.mcap.partial`): refused, not deleted.
    let partial = dir.join("run.mcap.partial");
    std::fs::copy(&rec, &partial).unwrap();
    let out = export(&partial, &rec, &[]);
    assert!(!out.status.success());
    assert_eq!(
        std::fs::read(&partial).unwrap(),
        before,
        "the recording is kept"
    );
    // Out-of-range settings are refused with what was wrong.
    for (flag, value) in [
        ("--image-hz", "nan"),
        ("--pose-hz", "0"),
        ("--jpeg-quality", "0"),
        ("--image-width-px", "1"),
    ] {
        let out = export(&rec, &out_path, &[flag, value]);
        assert!(!out.status.success(), "{flag} {value} accepted");
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("error"),
            "{flag}"
        );
    }
}

/// A reader process, killed when the test ends however it ends.
struct Spawned(std::process::Child);

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_reader(args: &[&str], path: &Path) -> Spawned {
    Spawned(
        Command::new("python3")
            .arg(common::FOXGLOVE_READER)
            .args(args)
            .stdout(std::fs::File::create(path).unwrap())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("python3 runs"),
    )
}

#[test]
fn the_live_view_serves_poses_that_match_the_bus_and_a_stalled_client_holds_nothing_up() {
    let dir = scratch_dir("live-view");
    let domain = common::domain("view");
    let _sim = Agvloc::spawn(
        &domain,
        &["sim", "--realtime", "--duration", "40", "--frames-hz", "2"],
    );
    let mut view = Agvloc::spawn(
        &domain,
        &[
            "view",
            "--bind",
            "127.0.0.1:0",
            "--json",
            "--duration-s",
            "20",
        ],
    );
    let ready = view.next_json();
    let url = ready["listening"].as_str().unwrap().to_owned();
    assert!(url.starts_with("ws://127.0.0.1:"), "{ready}");
    let mut echo = Agvloc::spawn(
        &domain,
        &["bus", "echo", "fusion/pose", "--json", "--count", "900"],
    );

    // A client that subscribes to everything and then reads nothing, beside one that reads.
    let mut stalled = spawn_reader(
        &["ws", &url, "--seconds", "40", "--stall"],
        &dir.join("stalled.json"),
    );
    let j = reader(&[
        "ws",
        &url,
        "--seconds",
        "8",
        "--topic",
        "/fusion/pose",
        "--topic",
        "/fusion/stats",
        "--topic",
        "/scene",
        "--topic",
        "/tf",
        "--topic",
        "/rates",
        "--topic",
        "/camera/image",
        "--topic",
        "/camera/annotations",
        "--topic",
        "/health",
    ]);
    assert_clean(&j);

    // The bus, as agvloc's own echo printed it over the same time (held until its end, so
    // that a pipe the test does not read yet never makes it fall behind).
    let mut bus: BTreeMap<u64, Value> = BTreeMap::new();
    for v in echo.next_json()["messages"].as_array().unwrap() {
        bus.insert(v["header"]["t_event_ns"].as_u64().unwrap(), v.clone());
    }
    let (first, last) = (*bus.keys().next().unwrap(), *bus.keys().last().unwrap());

    // Each pose the client decoded is a bus message, to the bit, its time shifted by one
    // offset (the view's Unix time of the monotonic clock's zero). The pose's stats, logged
    // with it (same log time), say its bus time and sequence number.
    let stats: BTreeMap<u64, &Value> = items(&j, "/fusion/stats")
        .iter()
        .map(|s| (s["log_time_ns"].as_u64().unwrap(), &s["value"]))
        .collect();
    let mut offsets = std::collections::BTreeSet::new();
    let mut matched = 0;
    for p in items(&j, "/fusion/pose") {
        let v = &p["value"];
        // A pose logged while the client was still subscribing has no stats: skipped.
        let Some(s) = stats.get(&p["log_time_ns"].as_u64().unwrap()) else {
            continue;
        };
        let t = s["t_event_ns"].as_u64().unwrap();
        offsets.insert(v["timestamp"].as_u64().unwrap() - t);
        if t < first || t > last {
            continue;
        }
        let b = bus.get(&t).unwrap_or_else(|| {
            let near: Vec<_> = bus.range(t.saturating_sub(50_000_000)..t + 50_000_000).map(|(k, v)| (*k, v["header"]["seq"].clone())).collect();
            panic!("no bus pose at {t} (seq {}); near: {near:?}; bus {} from {first} to {last}, last seqs {:?}", s["seq"], bus.len(), bus.values().rev().take(3).map(|v| v["header"]["seq"].clone()).collect::<Vec<_>>())
        });
        assert_eq!(b["header"]["seq"], s["seq"]);
        assert_eq!(
            v["pose"]["position"]["x"].as_f64(),
            b["payload"]["x_m"].as_f64()
        );
        assert_eq!(
            v["pose"]["position"]["y"].as_f64(),
            b["payload"]["y_m"].as_f64()
        );
        assert!(
            wrap(yaw(&v["pose"]["orientation"]) - b["payload"]["yaw_rad"].as_f64().unwrap()).abs()
                < 1e-12
        );
        matched += 1;
    }
    assert!(matched >= 30, "{matched} poses matched the bus");
    assert_eq!(offsets.len(), 1, "one clock offset: {offsets:?}");
    // The scene reached the client; the view still served it while the other client stalled.
    let scene = &items(&j, "/scene")[0]["value"]["entities"];
    assert!(scene
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e["id"] == "target"));
    assert!(!items(&j, "/rates").is_empty());
    // Health: the simulator reports as a node.
    let health = items(&j, "/health");
    assert!(
        health
            .iter()
            .any(|h| h["value"]["nodes"]["sim"]["status"] == "ok"),
        "{health:?}"
    );
    // The camera: small JPEGs of the simulated frames, each LED found and named.
    let images = items(&j, "/camera/image");
    assert!(!images.is_empty());
    assert!(images.iter().all(|i| i["value"]["data"]["head"]
        .as_str()
        .unwrap()
        .starts_with("ffd8")));
    let ann = items(&j, "/camera/annotations");
    assert!(
        ann.iter()
            .any(|a| a["value"]["texts"].as_array().unwrap().len() == 16),
        "16 LED ids on a frame"
    );
    assert!(view.wait_success(), "the view ended cleanly");
    let summary = view.next_json();
    assert!(summary["clients_max"].as_u64().unwrap() >= 2, "{summary}");
    assert!(summary["stopped_cleanly"].is_boolean(), "{summary}");
    eprintln!("view summary: {summary}");
    // The stalled client was still connected when the view ended: it did not hold it.
    assert!(
        stalled.0.try_wait().unwrap().is_none(),
        "the stalled client outlived the view"
    );
    drop(stalled);
}

#[test]
fn bench_view_times_a_frame_it_fully_matches() {
    let out = run_ok(&["bench", "view", "--iterations", "2", "--json"]);
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frame"]["matched"], 16, "{v}");
    assert_eq!(v["window"]["matched"], 16, "{v}");
    assert_eq!(v["window"]["image_px"], serde_json::json!([640, 512]));
    assert!(v["fusion_pose_us"]["median"].as_f64().unwrap() > 0.0);
}

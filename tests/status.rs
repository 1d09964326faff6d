//! `agvloc status` reads every node's `health` reports off the bus: a running camera node shows
//! as `ok` with its counters and rates; an empty domain shows no node.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{domain, run, scratch_dir, wait_until, Agvloc};

fn status(d: &str) -> serde_json::Value {
    let out = run(&["--domain", d, "status", "--listen-s", "2.5", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn status_shows_each_node_from_its_health_reports() {
    let d = domain("status");
    assert_eq!(
        status(&d)["nodes"],
        serde_json::json!([]),
        "nobody there yet"
    );

    let dir = scratch_dir("status");
    for k in 0..3u8 {
        image::GrayImage::from_pixel(64, 48, image::Luma([k * 40]))
            .save(dir.join(format!("f{k}.png")))
            .unwrap();
    }
    let folder = dir.to_str().unwrap();
    let _camera = Agvloc::spawn(
        &d,
        &[
            "camera",
            "stream",
            "--device",
            folder,
            "--rate-hz",
            "25",
            "--loop",
            "--publish",
        ],
    );
    let mut node = serde_json::Value::Null;
    wait_until("the camera node reports twice", || {
        let s = status(&d);
        node = s["nodes"]
            .as_array()
            .unwrap()
            .iter()
            .find(|n| n["node"] == "camera")
            .cloned()
            .unwrap_or_default();
        node["in_rate_hz"].is_number()
    });
    assert_eq!(node["state"], "ok", "{node}");
    assert!(node["messages_in"].as_u64().unwrap() > 0, "{node}");
    assert!(node["out_rate_hz"].as_f64().unwrap() > 0.0, "{node}");
    assert_eq!(node["errors"], 0, "{node}");
    assert!(node["age_s"].as_f64().unwrap() < 3.0, "{node}");
}

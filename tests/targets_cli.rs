//! `agvloc targets check` and `design`, and a frame of two targets through `render` and `locate`,
//! as a user runs them (docs/targets.md).

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

mod common;

use common::run as agvloc;

fn json(out: &std::process::Output) -> serde_json::Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

fn doc(name: &str) -> String {
    format!("{}/docs/targets/{name}", env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn the_example_hall_passes_the_check_and_the_reference_grid_does_not() {
    let out = agvloc(&["targets", "check", &doc("example-hall.toml"), "--json"]);
    let r = json(&out);
    assert!(out.status.success(), "{r}");
    assert_eq!(r["passed"], true);
    assert_eq!(r["targets"].as_array().unwrap().len(), 4);
    assert_eq!(r["blob_sets"], 4 * 4 * 11 * 2 * 5);
    assert_eq!(r["confusions"], serde_json::json!([]));
    // The reference target's grid: subsets of 6–9 LEDs fit shifted LEDs (docs/targets.md).
    // Not told apart is exit 3 (bad input is 1).
    let out = agvloc(&["targets", "check", &doc("T1.toml"), "--json"]);
    let r = json(&out);
    assert_eq!(out.status.code(), Some(3), "{r}");
    assert_eq!(r["passed"], false);
    let wrong = r["self_confusions"].as_array().unwrap();
    assert!(!wrong.is_empty());
    for w in wrong {
        assert!(w["leds_matched"].as_u64() <= Some(9), "{w}");
        assert!(w["camera_error_mm"].as_f64() > Some(50.0), "{w}");
    }
    // Bad input: a clear error, in JSON when asked.
    let out = agvloc(&["targets", "check", "/nonexistent.toml", "--json"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(json(&out)["error"]["message"]
        .as_str()
        .unwrap()
        .contains("/nonexistent.toml"));
    let out = agvloc(&[
        "targets",
        "check",
        &doc("T1.toml"),
        "--distances-m",
        "NaN",
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(json(&out)["error"]["message"]
        .as_str()
        .unwrap()
        .contains("distance"));
}

#[test]
fn a_designed_layout_is_written_and_told_apart() {
    let d = common::scratch_dir("targets-design");
    let grid = [
        "--distances-m",
        "4,9",
        "--max-bearing-deg",
        "40",
        "--bearing-step-deg",
        "20",
        "--subsets",
        "2",
    ];
    let t1 = doc("T1.toml");
    let mut args = vec![
        "targets",
        "design",
        "--count",
        "2",
        "--with",
        t1.as_str(),
        "--out",
        d.to_str().unwrap(),
        "--json",
    ];
    args.extend(grid);
    let out = agvloc(&args);
    let r = json(&out);
    assert!(out.status.success(), "{r}");
    let layouts = r["layouts"].as_array().unwrap();
    assert_eq!(layouts.len(), 2);
    assert_eq!(layouts[0]["name"], "T2");
    assert_eq!(layouts[1]["id"], 3);
    // The files are target.tomls the check reads, and the two are told apart from each other.
    let files: Vec<String> = layouts
        .iter()
        .map(|l| l["file"].as_str().unwrap().to_owned())
        .collect();
    assert!(Path::new(&files[0]).exists());
    // With the --with target too: a lone target.toml takes the lowest free id (T1 first: 1).
    let mut check = vec![
        "targets",
        "check",
        t1.as_str(),
        files[0].as_str(),
        files[1].as_str(),
        "--json",
    ];
    check.extend(grid);
    let out = agvloc(&check);
    let c = json(&out);
    // No layout is confused with another; T1's own wrong matches, where this small grid finds
    // them, fail it (exit 3).
    assert_eq!(c["confusions"], serde_json::json!([]));
    let own = !c["self_confusions"].as_array().unwrap().is_empty();
    assert_eq!(out.status.code(), Some(if own { 3 } else { 0 }), "{c}");
    let ids: Vec<_> = c["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].clone())
        .collect();
    assert_eq!(ids, vec![1, 2, 3]);
    let out = agvloc(&[
        "targets",
        "design",
        "--count",
        "2",
        "--names",
        "A,A",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("\"A\" twice"));
    let out = agvloc(&[
        "targets",
        "design",
        "--count",
        "0",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--count 0"));
}

#[test]
fn a_frame_of_two_targets_is_rendered_and_located_as_one_of_them() {
    let d = common::scratch_dir("targets-locate");
    let frame = d.join("two.png");
    let hall = doc("example-hall.toml");
    let out = agvloc(&[
        "render",
        "--target",
        &hall,
        "--view-target",
        "2",
        "--view",
        "7,10,2",
        "--out",
        frame.to_str().unwrap(),
        "--json",
    ]);
    let truth = json(&out);
    assert!(out.status.success(), "{truth}");
    assert_eq!(truth["view_target_id"], 2);
    let per = |id: u64| {
        truth["leds"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|l| l["target_id"] == id)
            .count()
    };
    assert_eq!((per(1), per(2)), (16, 16), "both boards in the frame");
    let out = agvloc(&[
        "locate",
        "--image",
        frame.to_str().unwrap(),
        "--target",
        &hall,
        "--json",
    ]);
    let r = json(&out);
    assert!(out.status.success(), "{r}");
    let id = r["target_id"].as_u64().unwrap();
    assert!(id == 1 || id == 2, "{r}");
    assert_eq!(r["matched"], 16);
    // Every blob the pose uses is an LED of the target named, at its rendered place.
    let leds = truth["leds"].as_array().unwrap();
    for (b, led) in r["blobs"]
        .as_array()
        .unwrap()
        .iter()
        .zip(r["led_ids"].as_array().unwrap())
    {
        let Some(led) = led.as_u64() else { continue };
        let (u, v) = (b["u"].as_f64().unwrap(), b["v"].as_f64().unwrap());
        let t = leds
            .iter()
            .find(|l| (l["u"].as_f64().unwrap() - u).hypot(l["v"].as_f64().unwrap() - v) < 1.0)
            .unwrap();
        assert_eq!(
            (t["target_id"].as_u64(), t["id"].as_u64()),
            (Some(id), Some(led))
        );
    }
    let out = agvloc(&[
        "render",
        "--target",
        &hall,
        "--view-target",
        "9",
        "--out",
        frame.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--view-target 9: no such target"));
}

#[test]
fn coverage_follows_a_path_through_the_hall_and_finds_where_no_target_is_in_view() {
    let path = doc("example-hall-path.csv");
    let hall = doc("example-hall.toml");
    // The front camera, 2.83 m ahead: a target in view all along; H1 (or H2) → H3 → H4.
    let out = agvloc(&["targets", "coverage", &hall, "--path", &path, "--json"]);
    let r = json(&out);
    assert!(out.status.success(), "{r}");
    assert_eq!(r["passed"], true);
    let front = &r["cameras"][0];
    assert_eq!(front["covered_fraction"], 1.0);
    let to: Vec<u64> = front["handovers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["to_target"].as_u64().unwrap())
        .collect();
    assert!(
        to.len() == 3 && to[1..] == [3, 4] && [1, 2].contains(&to[0]),
        "{r}"
    );
    // With a back camera 2.83 m behind: at the start it is too near the pair (under 3.5 m)
    // and too far off H3's normal: a stretch without a target, exit 3, still one JSON object.
    let out = agvloc(&[
        "targets",
        "coverage",
        &hall,
        "--path",
        &path,
        "--camera-mm",
        "2830,0",
        "--camera-mm",
        "-2830,0",
        "--json",
    ]);
    let r = json(&out);
    assert_eq!(out.status.code(), Some(3), "{r}");
    assert_eq!(r["passed"], false);
    let back = &r["cameras"][1];
    let gaps = back["gaps"].as_array().unwrap();
    assert_eq!(gaps.len(), 1, "{r}");
    assert_eq!(gaps[0]["from_s"], 0.0);
    let f = back["covered_fraction"].as_f64().unwrap();
    let gap = gaps[0]["to_s"].as_f64().unwrap();
    assert!((f - (1.0 - gap / 50.0)).abs() < 1e-9, "{r}");
    // Bad input is exit 1: targets without a facing, a path that goes back in time.
    let out = agvloc(&[
        "targets",
        "coverage",
        &doc("T1.toml"),
        "--path",
        &path,
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(json(&out)["error"]["message"]
        .as_str()
        .unwrap()
        .contains("facing_deg"));
    let dir = common::scratch_dir("coverage");
    let back_in_time = dir.join("p.csv");
    std::fs::write(&back_in_time, "t_s,x_m,y_m,yaw_deg\n1,0,0,0\n0,1,0,0\n").unwrap();
    let out = agvloc(&[
        "targets",
        "coverage",
        &hall,
        "--path",
        back_in_time.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("back in time"));
}

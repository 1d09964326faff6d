//! `agvloc render` and `agvloc locate` as a user runs them: a rendered frame located with the
//! JSON contract of docs/design.md §5, an annotated PNG, and clear errors (non-zero exit, no panic) for
//! bad input.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

mod common;

use common::run as agvloc;

fn dir(tag: &str) -> common::Scratch {
    common::scratch_dir(&format!("vision-{tag}"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_rendered_frame_is_located_with_the_json_contract() {
    let d = dir("ok");
    let frame = d.join("f.png");
    let out = agvloc(&[
        "render",
        "--view",
        "7,-30,10",
        "--occlude",
        "4,9",
        "--reflections",
        "2",
        "--lamps",
        "2",
        "--seed",
        "3",
        "--out",
        s(&frame),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let truth: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(truth["leds"].as_array().unwrap().len(), 14);
    let ann = d.join("annotated.png");
    let out = agvloc(&[
        "locate",
        "--image",
        s(&frame),
        "--annotate",
        s(&ann),
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["matched"], 14);
    let blobs = v["blobs"].as_array().unwrap();
    let ids = v["led_ids"].as_array().unwrap();
    assert_eq!(blobs.len(), ids.len());
    // Every matched blob is at its LED's true centre; the others are the spurious spots.
    for (b, id) in blobs.iter().zip(ids) {
        let (u, vv) = (b["u"].as_f64().unwrap(), b["v"].as_f64().unwrap());
        if id.is_null() {
            continue;
        }
        let t = truth["leds"]
            .as_array()
            .unwrap()
            .iter()
            .find(|l| l["id"] == *id)
            .unwrap();
        let e = ((u - t["u"].as_f64().unwrap()).powi(2) + (vv - t["v"].as_f64().unwrap()).powi(2))
            .sqrt();
        assert!(e < 0.05, "LED {id}: {e} px");
        assert!(b["pixels"].as_u64().unwrap() >= 16 && b["peak"].as_u64().unwrap() > 100);
    }
    let rejected: Vec<_> = v["rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].clone())
        .collect();
    assert_eq!(rejected, vec![serde_json::json!(4), serde_json::json!(9)]);
    for k in ["x_mm", "y_mm", "z_mm"] {
        let e = v["camera_in_world"][k].as_f64().unwrap()
            - truth["camera_in_world"][k].as_f64().unwrap();
        assert!(e.abs() < 5.0, "{k} off by {e} mm");
    }
    assert_eq!(v["rvec"].as_array().unwrap().len(), 3);
    assert_eq!(v["tvec_mm"].as_array().unwrap().len(), 3);
    assert!(v["reprojection_rms_px"].as_f64().unwrap() < 0.05);
    assert!(v["timing_us"]["detect"].as_f64().unwrap() > 0.0);
    let png = std::fs::read(&ann).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // The same frame as Mono16 (a camera's 16-bit mode) gives the same LEDs.
    let grey = image::open(&frame).unwrap().to_luma8();
    let wide: Vec<u16> = grey.as_raw().iter().map(|&v| u16::from(v) * 256).collect();
    let f16 = d.join("f16.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(grey.width(), grey.height(), wide)
        .unwrap()
        .save(&f16)
        .unwrap();
    let out = agvloc(&["locate", "--image", s(&f16), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let w: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(w["matched"], 14);
    assert_eq!(w["led_ids"], v["led_ids"]);
}

#[test]
fn bad_input_gives_a_clear_error_and_a_non_zero_exit() {
    let d = dir("bad");
    let not_png = d.join("x.png");
    std::fs::write(&not_png, b"this is not an image").unwrap();
    let small = d.join("small.png");
    image::GrayImage::new(320, 240).save(&small).unwrap();
    let bad_toml = d.join("camera.toml");
    std::fs::write(&bad_toml, "width = 2560\nheight = 2048\nfx = \"long\"\n").unwrap();
    let dark = d.join("dark.png");
    image::GrayImage::new(2560, 2048).save(&dark).unwrap();
    let few = d.join("few.png");
    let out = agvloc(&[
        "render",
        "--view",
        "6,0",
        "--occlude",
        "0,1,2,3,4,5,6,7,8,9,10",
        "--out",
        s(&few),
    ]);
    assert!(out.status.success());
    for (args, says) in [
        (
            vec!["locate", "--image", s(&d.join("missing.png"))],
            "cannot read the image",
        ),
        (
            vec!["locate", "--image", s(&not_png)],
            "cannot read the image",
        ),
        (
            vec!["locate", "--image", s(&small)],
            "is 320×240, but the camera is 2560×2048",
        ),
        (
            vec!["locate", "--image", s(&dark), "--camera", s(&bad_toml)],
            "camera.toml:3",
        ),
        (vec!["locate", "--image", s(&dark)], "0 blobs found"),
        (
            vec!["locate", "--image", s(&few)],
            "5 blobs found: a pose needs at least 6",
        ),
        (
            vec!["render", "--view", "0.1,0", "--out", s(&few)],
            "--view",
        ),
    ] {
        let out = agvloc(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(err.contains(says), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

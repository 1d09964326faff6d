//! The camera driver's file backends through the command line: a folder of rendered frames
//! grabbed, streamed onto the bus and located there; a recording of them replayed as a camera;
//! bad devices refused with a clear error.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{domain, run, scratch_dir, Agvloc};

fn json(out: &std::process::Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("not JSON ({e}): {text}"))
}

#[test]
fn a_folder_of_frames_is_a_camera_grabbed_streamed_and_replayed() {
    let dir = scratch_dir("camera-files");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for (k, view) in ["6,0", "6,5", "6,10"].iter().enumerate() {
        let out = frames.join(format!("f{k}.png"));
        let r = run(&[
            "render",
            "--view",
            view,
            "--seed",
            &k.to_string(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    let folder = frames.to_str().unwrap();

    // Grab: three frames at 25 Hz, as PNGs with their times again.
    let copy = dir.join("copy");
    let g = run(&[
        "camera",
        "grab",
        "--device",
        folder,
        "--rate-hz",
        "25",
        "--fast",
        "--count",
        "3",
        "--out",
        copy.to_str().unwrap(),
        "--json",
    ]);
    assert!(g.status.success(), "{}", String::from_utf8_lossy(&g.stderr));
    let g = json(&g);
    assert_eq!(
        (g["frames"].as_u64(), g["width"].as_u64()),
        (Some(3), Some(2560)),
        "{g}"
    );
    assert_eq!(g["pixel_format"], "Mono8");
    let times = std::fs::read_to_string(copy.join("times.csv")).unwrap();
    assert_eq!(
        times.lines().nth(2).unwrap(),
        "frame-000002.png,40000.000,",
        "{times}"
    );
    for k in 0..3 {
        let a = image::open(frames.join(format!("f{k}.png")))
            .unwrap()
            .to_luma8();
        let b = image::open(copy.join(format!("frame-{:06}.png", k + 1)))
            .unwrap()
            .to_luma8();
        assert!(a == b, "frame {k} came back changed");
    }
    // The grabbed folder (with its times.csv) is a camera too, and asking more than it has
    // says so.
    let more = run(&[
        "camera",
        "grab",
        "--device",
        copy.to_str().unwrap(),
        "--fast",
        "--count",
        "5",
        "--json",
    ]);
    let more_json = json(&more);
    assert_eq!(more_json["frames"], 3);
    assert_eq!(more_json["ended"], true);

    // Streamed onto the bus and recorded, then the recording replayed as a camera.
    let d = domain("camfiles");
    let rec = dir.join("frames.mcap");
    let mut recorder = Agvloc::spawn(
        &d,
        &[
            "record",
            "--out",
            rec.to_str().unwrap(),
            "camera/frame",
            "--json",
        ],
    );
    let mut echo = Agvloc::spawn(
        &d,
        &["bus", "echo", "camera/frame", "--count", "3", "--json"],
    );
    common::wait_until("the recorder and the echo subscribe", || {
        let l = json(&run(&["--domain", &d, "bus", "list", "--json"]));
        l["topics"].as_array().is_some_and(|t| {
            t.iter().any(|t| {
                t["name"]
                    .as_str()
                    .is_some_and(|n| n.contains("camera/frame"))
                    && t["nodes"].as_u64() >= Some(2)
            })
        })
    });
    let s = run(&[
        "--domain",
        &d,
        "camera",
        "stream",
        "--device",
        folder,
        "--rate-hz",
        "25",
        "--publish",
        "--json",
    ]);
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    let s = json(&s);
    assert_eq!(s["counters"]["published"], 3, "{s}");
    assert_eq!(
        s["counters"]["copied"], 3,
        "files are copied once into the bus: {s}"
    );
    assert_eq!(s["state"]["state"], "ended");
    assert!(echo.wait_success());
    let e = echo.next_json();
    let msgs = e["messages"].as_array().unwrap();
    assert_eq!(msgs.len(), 3);
    // 40 ms apart on the host clock, as the sequence's rate says.
    let t = |i: usize| msgs[i]["header"]["t_event_ns"].as_u64().unwrap() as i64;
    assert!(((t(1) - t(0)) - 40_000_000).abs() < 5_000_000, "{e}");
    let _ = std::process::Command::new("kill")
        .args(["-INT", &recorder.child.id().to_string()])
        .status();
    assert!(recorder.wait_success());
    let r = run(&[
        "camera",
        "grab",
        "--device",
        rec.to_str().unwrap(),
        "--fast",
        "--count",
        "3",
        "--json",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(json(&r)["frames"], 3);
}

#[test]
fn bad_devices_and_settings_are_refused_saying_what_and_where() {
    let dir = scratch_dir("camera-bad");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec!["--device".into(), dir.join("empty").display().to_string()],
            "is not a folder",
        ),
        (
            vec!["--device".into(), dir.display().to_string()],
            "--rate-hz",
        ),
        (
            vec![
                "--device".into(),
                dir.join("nothing.mcap").display().to_string(),
            ],
            "nothing.mcap",
        ),
        (
            vec![
                "--device".into(),
                dir.display().to_string(),
                "--rate-hz".into(),
                "NaN".into(),
            ],
            "finite",
        ),
        (
            vec![
                "--device".into(),
                dir.display().to_string(),
                "--window".into(),
                "1,2,3".into(),
            ],
            "X,Y,WIDTH,HEIGHT",
        ),
        (
            vec![
                "--device".into(),
                dir.display().to_string(),
                "--pixel-format".into(),
                "RGB8".into(),
            ],
            "Mono8",
        ),
    ];
    for (args, want) in cases {
        let mut all = vec!["camera".to_string(), "grab".into()];
        all.extend(args.clone());
        all.push("--json".into());
        let refs: Vec<&str> = all.iter().map(String::as_str).collect();
        let out = run(&refs);
        assert!(!out.status.success(), "{args:?} was accepted");
        let j = json(&out);
        let msg = j["error"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_owned();
        assert!(msg.contains(want), "{args:?}: {msg}");
    }
}

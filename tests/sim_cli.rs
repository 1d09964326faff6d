//! `agvloc sim`, the main job, as a user runs it: the JSON contract, determinism, plots, bad
//! arguments, and `--realtime` as a live source on the bus.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_mocks::sim::METHODS;

use common::{domain, Agvloc};
use std::process::Command;

fn sim(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .arg("sim")
        .args(args)
        .output()
        .unwrap()
}

fn sim_json(args: &[&str]) -> serde_json::Value {
    let out = sim(&[args, &["--json"]].concat());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1, "one JSON object: {text}");
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_json_contract_holds_and_the_same_seed_prints_the_same() {
    let mut a = sim_json(&["--seed", "7"]);
    let mut b = sim_json(&["--seed", "7"]);
    assert!(a["runtime_s"].as_f64().unwrap() > 0.0);
    a.as_object_mut().unwrap().remove("runtime_s");
    b.as_object_mut().unwrap().remove("runtime_s");
    assert_eq!(a, b);
    assert_eq!(a["scenario"], "paper-kinematic");
    assert_eq!(a["seed"], 7);
    assert_eq!(a["methods"].as_object().unwrap().len(), METHODS.len());
    for m in METHODS {
        for k in ["position_rmse_mm", "position_max_mm", "yaw_rmse_deg"] {
            let v = a["methods"][m][k].as_f64().unwrap();
            assert!(v > 0.0 && v < 100.0, "{m}.{k} = {v}");
        }
        assert_eq!(a["methods"][m]["availability"], 1.0, "{m}");
        assert!(a["methods"][m]["failed"].is_null(), "{m}");
        let nees = a["methods"][m]["nees_median"].as_f64().unwrap();
        assert!(nees > 0.0 && nees < 20.0, "{m}: NEES {nees}");
    }
    let rmse = |m: &str| a["methods"][m]["position_rmse_mm"].as_f64().unwrap();
    assert!(rmse("agvloc") < rmse("paper") && rmse("paper") < rmse("srcdkf"));
    // The ratios are those of the rows.
    let r = &a["ratios"];
    for (k, m) in [
        ("agvloc_to_paper", "paper"),
        ("agvloc_to_paper_tuned", "paper_tuned"),
        ("agvloc_to_limit", "limit"),
    ] {
        let want = rmse("agvloc") / rmse(m);
        assert!((r[k].as_f64().unwrap() - want).abs() < 1e-5, "{k}: {r}");
    }
    // agvloc's vibration settings were measured, not told: near the model's, not equal.
    let v = &a["vibration_calibration"];
    let tau = v["correlation_tau_s"].as_f64().unwrap();
    assert!((tau - 0.1).abs() < 0.05, "{v}");
    assert_eq!(v["poor_fit"], false);
    assert_eq!(a["output_rate_hz"], 60.0);
    assert_eq!(a["dead_reckoning"]["outage_s"], 0.0);
    let c = sim_json(&["--seed", "8"]);
    assert_ne!(a["methods"], c["methods"]);
    // The AGV was calibrated before the run: what was fitted is near the hardware's truth,
    // and little bias is left over the working area.
    let cal = &a["calibration"];
    assert_eq!(cal["method"], "agvloc");
    assert_eq!(cal["stations"], 12);
    let f = |k: &str| {
        cal["fitted"]["rotation_centre_body_mm"][k.parse::<usize>().unwrap()]
            .as_f64()
            .unwrap()
    };
    let h = |k: &str| {
        cal["hardware"]["rotation_centre_body_mm"][k.parse::<usize>().unwrap()]
            .as_f64()
            .unwrap()
    };
    assert!(
        (f("0") - h("0")).abs() < 2.0 && (f("1") - h("1")).abs() < 2.0,
        "{cal}"
    );
    assert!(
        cal["residual"]["working_area_bias_rms_mm"]
            .as_f64()
            .unwrap()
            < 0.5,
        "{cal}"
    );
}

#[test]
fn the_calibration_is_chosen_and_the_paper_one_leaves_more_bias() {
    let bias = |c: &str| {
        let v = sim_json(&["--seed", "9", "--duration", "5", "--calibration", c]);
        assert_eq!(v["calibration"]["method"], c);
        v["calibration"]["residual"]["working_area_bias_rms_mm"]
            .as_f64()
            .unwrap()
    };
    let (agvloc, paper, ideal) = (bias("agvloc"), bias("paper"), bias("ideal"));
    assert_eq!(ideal, 0.0);
    // Seed 9's lens is 0.037 % off: Eq. 9 alone cannot take that out.
    assert!(agvloc < 0.5 && paper > 2.0 * agvloc, "{agvloc} {paper}");
}

#[test]
fn target_loss_reports_dead_reckoning_and_static_reports_stations() {
    let t = sim_json(&["--scenario", "target-loss"]);
    let d = &t["dead_reckoning"];
    assert_eq!(d["outage_s"], 6.0);
    assert!(d["max_error_mm"].as_f64().unwrap() <= 10.0, "{d}");
    assert!(d["lost_s"].as_f64().unwrap() > 0.9);
    assert_eq!(d["valid_past_limit"], 0);
    assert!(d["back_to_tracking_s"].as_f64().unwrap() <= 2.0, "{d}");
    // Vision alone has no output without the target: it fails the availability rule, loudly.
    assert!(t["methods"]["vision_only"]["failed"].is_string(), "{t}");
    assert!(t["methods"]["agvloc"]["failed"].is_null());
    // One error source on its own, on the clean path: the outliers, refused by the gate.
    let o = sim_json(&["--hard-errors", "outliers", "--seed", "3"]);
    assert!(o["agvloc"]["vision_rejected"].as_u64().unwrap() > 0, "{o}");
    assert!(o["outages"].as_array().unwrap().is_empty());
    let h = sim_json(&["--scenario", "paper-hard", "--seed", "3"]);
    assert_eq!(h["outages"].as_array().unwrap().len(), 2);
    assert!(
        h["methods"]["agvloc"]["availability"].as_f64().unwrap() >= 0.99,
        "{h}"
    );
    assert!(h["agvloc"]["vision_rejected"].as_u64().unwrap() > 0, "{h}");
    let s = sim_json(&["--scenario", "paper-static", "--duration", "3"]);
    assert_eq!(s["stations"].as_array().unwrap().len(), 20);
    assert!(s["methods"]["agvloc"]["position_rmse_mm"].as_f64().unwrap() < 3.0);
}

#[test]
fn plots_are_written_as_png() {
    // A directory sim makes itself, inside this test's scratch.
    let scratch = common::scratch_dir("plots");
    let dir = scratch.join("plots");
    let v = sim_json(&["--duration", "10", "--plots", dir.to_str().unwrap()]);
    let plots = v["plots"].as_array().unwrap();
    assert_eq!(plots.len(), 3);
    for p in plots {
        let bytes = std::fs::read(p.as_str().unwrap()).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        assert!(bytes.len() > 10_000, "a plot, not an empty image");
    }
}

#[test]
fn the_long_path_reports_its_hand_overs_and_what_each_camera_gave() {
    let one = sim_json(&["--scenario", "long-path", "--seed", "3"]);
    let two = sim_json(&["--scenario", "long-path", "--seed", "3", "--cameras", "2"]);
    assert_eq!(one["cameras"], 1);
    assert_eq!(two["cameras"], 2);
    assert!(one["back_calibration"].is_null());
    // The two chains' calibrated relation: the back rotation centre 5.66 m behind the front
    // one, as the hardware's within the calibration's millimetres.
    let rel = &two["chain_relation"];
    assert!(
        (rel["back_from_front_mm"][0].as_f64().unwrap() + 5660.0).abs() < 30.0,
        "{rel}"
    );
    assert!(rel["error_mm"].as_f64().unwrap() < 3.0, "{rel}");
    assert!(rel["yaw_error_deg"].as_f64().unwrap().abs() < 0.1, "{rel}");
    assert!(one["chain_relation"].is_null());
    assert!(
        two["back_calibration"]["residual"]["rotation_centre_mm"]
            .as_f64()
            .unwrap()
            < 2.0
    );
    let a = |j: &serde_json::Value, k: &str| j["methods"]["agvloc"][k].as_f64().unwrap();
    for j in [&one, &two] {
        assert!(a(j, "availability") >= 0.99, "{j}");
        assert!(j["methods"]["agvloc"]["failed"].is_null());
        assert_eq!(
            j["methods"]["limit"]["failed"],
            "not modelled for several targets or two cameras"
        );
        let hs = j["handovers"].as_array().unwrap();
        assert!(!hs.is_empty());
        let mut worst = 0.0f64;
        for h in hs {
            assert!(h["from_target"].as_u64().is_some() && h["to_target"].as_u64().is_some());
            assert!(h["turn_s"].as_f64().unwrap() > 0.0);
            assert_eq!(h["invalid_s"], 0.0, "{h}");
            worst = worst.max(h["max_error_mm"].as_f64().unwrap());
        }
        assert_eq!(j["handover_max_error_mm"].as_f64().unwrap(), worst);
    }
    assert_eq!(one["handovers"].as_array().unwrap().len(), 6);
    assert_eq!(two["handovers"].as_array().unwrap().len(), 12);
    let per_camera = |j: &serde_json::Value, k: &str| -> Vec<u64> {
        j["agvloc"][k]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect()
    };
    assert_eq!(per_camera(&one, "vision_used_by_camera").len(), 1);
    let u = per_camera(&two, "vision_used_by_camera");
    assert!(u.len() == 2 && u.iter().all(|&n| n > 3000), "{u:?}");
    // The front camera's frames are the same in both runs (the back camera's noise is drawn
    // after the front's, the odometry's and the IMU's), and nearly all of them are used.
    let (f1, f2) = (
        per_camera(&one, "vision_by_camera"),
        per_camera(&two, "vision_by_camera"),
    );
    assert_eq!(f1[0], f2[0]);
    assert!(u[0] * 100 >= f2[0] * 99, "{u:?} of {f2:?}");
}

#[test]
fn bad_arguments_are_refused_clearly() {
    for (args, says) in [
        (&["--scenario", "nowhere"][..], "unknown scenario"),
        (&["--duration=-3"][..], "--duration"),
        (&["--duration", "0"][..], "--duration"),
        (&["--calibration", "guess"][..], "--calibration"),
        (
            &["--scenario", "paper-static", "--realtime"][..],
            "driving scenario",
        ),
        (&["--hard-errors", "gremlins"][..], "unknown `gremlins`"),
        (&["--vibration-tau", "9"][..], "--vibration-tau"),
        (&["--vibration-tau", "NaN"][..], "--vibration-tau"),
        (
            &["--scenario", "paper-static", "--record", "/tmp/x.mcap"][..],
            "driving scenario",
        ),
        // A simulated source does not publish into the production domain unless told.
        (
            &["--realtime", "--domain", "agvloc"][..],
            "--into-production",
        ),
        (&["--into-production"][..], "--realtime"),
        (&["--cameras", "3"][..], "--cameras"),
        (&["--cameras", "2"][..], "needs a long-path scenario"),
        (
            &["--scenario", "long-path", "--vision", "render"][..],
            "draws one target",
        ),
        (
            &["--scenario", "long-path", "--cameras", "2", "--realtime"][..],
            "plays one camera",
        ),
    ] {
        let out = sim(args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

#[test]
fn a_simulated_hall_never_runs_in_the_production_domain() {
    for extra in [&[][..], &["--into-production"][..]] {
        let mut args = vec!["--domain", "agvloc", "mock", "hall", "--json"];
        args.extend_from_slice(extra);
        let out = common::run(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("never runs in the production bus domain"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn realtime_is_a_live_source_of_the_fused_pose() {
    let d = domain("simlive");
    let mut echo = Agvloc::spawn(
        &d,
        &["bus", "echo", "fusion/pose", "--count", "3", "--jsonl"],
    );
    // The echo may join after the first poses: it takes whatever comes next.
    let mut live = Agvloc::spawn(&d, &["sim", "--realtime", "--duration", "1"]);
    let mut last = 0;
    for _ in 0..3 {
        let m = echo.next_json();
        let t = m["header"]["t_event_ns"].as_u64().unwrap();
        assert!(t > last);
        last = t;
        assert_eq!(m["payload"]["state"], 1, "tracking: {m}");
    }
    assert!(echo.wait_success());
    assert!(live.wait_success());
}

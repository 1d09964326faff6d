//! `agvloc calibrate` as an integrator runs it: CSV measurements in, TOML out, checked against
//! the truth the measurements were made from. The rotation-centre calibration runs on camera
//! poses that `agvloc locate` found in rendered frames, so the whole chain is tested.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agvloc_fusion::files;
use agvloc_fusion::mounting::Mounting;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::target::Target;
use nalgebra::{Matrix3, Rotation2, Rotation3, Vector2, Vector3};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Output;

mod common;

use common::run as agvloc;

fn ok_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn failure(out: &Output) -> String {
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!e.contains("panicked"), "{e}");
    e
}

fn dir(tag: &str) -> common::Scratch {
    common::scratch_dir(&format!("cal-{tag}"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_target_is_placed_from_its_ball_seats() {
    let d = dir("target");
    // CMM frame → world: turned and moved as a laser tracker might see it.
    let r = Rotation3::from_euler_angles(0.01, -0.02, 2.9);
    let t = Vector3::new(1.2, -3.4, 0.9);
    let truth = Target::default();
    let mut leds = String::from("id,x_mm,y_mm,z_mm\n");
    for l in &truth.leds {
        let c = r.inverse() * (l.position_m - t) * 1e3;
        writeln!(leds, "{},{:.4},{:.4},{:.4}", l.id, c[0], c[1], c[2]).unwrap();
    }
    // Five seats on the board, around its LEDs (CMM frame).
    let centre = r.inverse() * (truth.centre_m - t);
    let seats = [
        Vector3::new(-0.28, -0.16, 0.0),
        Vector3::new(0.28, -0.16, 0.01),
        Vector3::new(0.28, 0.16, 0.0),
        Vector3::new(-0.28, 0.16, 0.02),
        Vector3::new(0.0, 0.0, 0.05),
    ]
    .map(|o| centre + o);
    let mut balls =
        String::from("ball,cmm_x_mm,cmm_y_mm,cmm_z_mm,world_x_mm,world_y_mm,world_z_mm\n");
    // The laser tracker's few micrometres of noise, fixed here.
    let noise = [4.0, -7.0, 3.0, 9.0, -2.0];
    for (i, c) in seats.iter().enumerate() {
        let w = (r * c + t) * 1e3 + Vector3::repeat(noise[i] * 1e-3);
        let c = c * 1e3;
        writeln!(
            balls,
            "B{i},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}",
            c[0], c[1], c[2], w[0], w[1], w[2]
        )
        .unwrap();
    }
    std::fs::write(d.join("leds.csv"), &leds).unwrap();
    std::fs::write(d.join("balls.csv"), &balls).unwrap();
    let out = d.join("target.toml");
    let args = |balls: &str| {
        vec![
            "calibrate".to_string(),
            "target".into(),
            "--leds".into(),
            s(&d.join("leds.csv")).into(),
            "--balls".into(),
            s(&d.join(balls)).into(),
            "--out".into(),
            s(&out).into(),
            "--json".into(),
        ]
    };
    let run = |a: Vec<String>| agvloc(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let v = ok_json(&run(args("balls.csv")));
    assert_eq!(v["balls"].as_array().unwrap().len(), 5);
    assert!(v["rms_mm"].as_f64().unwrap() < 0.02, "{v}");
    let placed = files::load_target(&out).unwrap();
    for (a, b) in placed.leds.iter().zip(&truth.leds) {
        assert_eq!(a.id, b.id);
        assert!((a.position_m - b.position_m).norm() < 2e-5, "LED {}", a.id);
    }

    // A seat measured 1 mm wrong is refused by name, and nothing is written.
    std::fs::remove_file(&out).unwrap();
    let mut lines: Vec<String> = balls.lines().map(String::from).collect();
    let f: Vec<&str> = lines[2].split(',').collect();
    let z: f64 = f[6].parse().unwrap();
    lines[2] = format!("{},{:.4}", f[..6].join(","), z + 1.0);
    let bad = lines.join("\n") + "\n";
    std::fs::write(d.join("bad.csv"), bad).unwrap();
    let e = failure(&run(args("bad.csv")));
    assert!(e.contains("ball B1") && e.contains("re-measure"), "{e}");
    assert!(!out.exists());
    // Balls in a line fix no rotation.
    let line = "ball,cmm_x_mm,cmm_y_mm,cmm_z_mm,world_x_mm,world_y_mm,world_z_mm\n\
                a,0,0,0,0,0,0\nb,100,0,0,100,0,0\nc,200,0,0,200,0,0\n";
    std::fs::write(d.join("line.csv"), line).unwrap();
    let e = failure(&run(args("line.csv")));
    assert!(e.contains("line.csv") && e.contains("lie on a line"), "{e}");
    // A typo in a value names the file and the line.
    std::fs::write(d.join("typo.csv"), balls.replacen("B0,", "B0,O", 1)).unwrap();
    let e = failure(&run(args("typo.csv")));
    assert!(e.contains("typo.csv:2:"), "{e}");
}

#[test]
fn the_rotation_centre_comes_from_located_frames() {
    let d = dir("rc");
    // The platform's axis is vertical; the camera centre sits 100 mm in front of it and 20 mm
    // to its left: the rotation centre is at (20, ·, −100) mm in the camera frame.
    let x_cen_cam = Vector3::new(0.02, 0.0, -0.10);
    let target = Target::default();
    let tc = target.centre_m;
    let mut csv =
        String::from("station,rvec_x_rad,rvec_y_rad,rvec_z_rad,tvec_x_mm,tvec_y_mm,tvec_z_mm\n");
    let mut frame = 0;
    for (st, (x, y)) in [(4.3, 0.4), (4.8, -0.7), (4.0, 1.1)].iter().enumerate() {
        let rc = Vector3::new(*x, *y, tc[2]);
        let facing = (tc[1] - y).atan2(tc[0] - x);
        for turn in [-12.0f64, 0.0, 12.0] {
            let yaw = facing + turn.to_radians();
            let p0 = Pose::looking(Vector3::zeros(), yaw, 0.0, 0.0);
            // X_cen_cam = R·(rc − c)  ⇒  c = rc − Rᵀ·X_cen_cam.
            let c = rc - p0.r.inverse() * x_cen_cam;
            let png = d.join(format!("f{frame}.png"));
            frame += 1;
            let pose = format!(
                "{},{},{},{}",
                c[0] * 1e3,
                c[1] * 1e3,
                c[2] * 1e3,
                yaw.to_degrees()
            );
            let out = agvloc(&[
                "render",
                "--pose",
                &pose,
                "--seed",
                &frame.to_string(),
                "--out",
                s(&png),
            ]);
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let v = ok_json(&agvloc(&["locate", "--image", s(&png), "--json"]));
            assert_eq!(v["matched"], 16, "{v}");
            let r = &v["rvec"];
            let t = &v["tvec_mm"];
            writeln!(
                csv,
                "S{st},{},{},{},{},{},{}",
                r[0], r[1], r[2], t[0], t[1], t[2]
            )
            .unwrap();
        }
    }
    std::fs::write(d.join("views.csv"), &csv).unwrap();
    let cal = d.join("calibration.toml");
    // Keys already there are kept.
    std::fs::write(&cal, "rotation_centre_body_mm = [2830.0, 0.0]\n").unwrap();
    let v = ok_json(&agvloc(&[
        "calibrate",
        "rotation-centre",
        "--views",
        s(&d.join("views.csv")),
        "--out",
        s(&cal),
        "--json",
    ]));
    assert_eq!(v["stations"].as_array().unwrap().len(), 3);
    let f = files::load_calibration(&cal).unwrap();
    let x = f.vision.rotation_centre_cam_m;
    eprintln!(
        "rotation centre [{:.3}, {:.3}, {:.3}] mm (truth 20, ·, −100), views agree to {} mm RMS",
        x[0] * 1e3,
        x[1] * 1e3,
        x[2] * 1e3,
        v["rms_mm"]
    );
    // Panning fixes the centre in the horizontal plane (camera x and z), to a millimetre.
    assert!(
        (x[0] - 0.02).abs() < 1e-3 && (x[2] + 0.10).abs() < 1e-3,
        "{x} {v}"
    );
    assert!(v["free_axis"][1].as_f64().unwrap().abs() > 0.99, "{v}");
    assert!(v["rms_mm"].as_f64().unwrap() < 1.0, "{v}");
    assert_eq!(
        f.rotation_centre_body_m,
        Some(Vector2::new(2.83, 0.0)),
        "the other keys are kept"
    );

    // One view per station fixes nothing.
    let one: String = csv
        .lines()
        .enumerate()
        .filter(|(i, _)| *i == 0 || i % 3 == 1)
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    std::fs::write(d.join("one.csv"), one).unwrap();
    let e = failure(&agvloc(&[
        "calibrate",
        "rotation-centre",
        "--views",
        s(&d.join("one.csv")),
        "--out",
        s(&cal),
    ]));
    assert!(e.contains("pairs of views"), "{e}");
}

#[test]
fn the_control_centre_calibration_recovers_what_the_stations_were_made_with() {
    let d = dir("cc");
    let mounting = Mounting {
        rotation_centre_body_m: Vector2::new(2.8312, -0.0147),
    };
    let (scale, bearing, yaw_offset) = (1.00021f64, 6e-5f64, 0.0017f64);
    // The stations are recorded with an earlier calibration (the command undoes it).
    let earlier = (1.0001f64, -2e-5f64, 0.001f64);
    let cal = d.join("calibration.toml");
    let write_earlier = || {
        let text = format!(
            "range_scale = {}\nbearing_offset_deg = {}\nyaw_offset_deg = {}\n",
            earlier.0,
            earlier.1.to_degrees(),
            earlier.2.to_degrees()
        );
        std::fs::write(&cal, text).unwrap();
    };
    write_earlier();
    let true_map = Rotation2::new(bearing).into_inner() * scale;
    let earlier_map = Rotation2::new(earlier.1).into_inner() * earlier.0;
    let mut csv = String::from(
        "station,rc_x_mm,rc_y_mm,agv_yaw_deg,target_x_mm,target_y_mm,truth_x_mm,truth_y_mm,truth_yaw_deg\n",
    );
    let target = Vector2::new(0.5, -0.2);
    for k in 0..10 {
        let dist = 4.0 + 0.55 * k as f64;
        let b = (k as f64 * 0.9).sin() * 0.6;
        let yaw = std::f64::consts::PI + b + (k as f64 * 1.7).cos() * 0.45;
        let rc = target + Vector2::new(b.cos(), b.sin()) * dist;
        let cc = mounting
            .to_control_centre(&Vector3::new(rc[0], rc[1], yaw), &Matrix3::zeros())
            .0;
        // Raw vision, then what the earlier calibration made of it.
        let raw = target + true_map.try_inverse().unwrap() * (rc - target);
        let seen = target + earlier_map * (raw - target);
        let seen_yaw = yaw + yaw_offset - earlier.2;
        let yaw_cell = if k == 3 {
            String::new()
        } else {
            format!("{:.6}", yaw.to_degrees())
        };
        writeln!(
            csv,
            "{k},{:.4},{:.4},{:.7},{:.1},{:.1},{:.4},{:.4},{yaw_cell}",
            seen[0] * 1e3,
            seen[1] * 1e3,
            seen_yaw.to_degrees(),
            target[0] * 1e3,
            target[1] * 1e3,
            cc[0] * 1e3,
            cc[1] * 1e3
        )
        .unwrap();
    }
    std::fs::write(d.join("stations.csv"), &csv).unwrap();
    let run = |fit: &str| {
        agvloc(&[
            "calibrate",
            "control-centre",
            "--stations",
            s(&d.join("stations.csv")),
            "--fit",
            fit,
            "--out",
            s(&cal),
            "--json",
        ])
    };
    let v = ok_json(&run("full"));
    assert!(v["rms_mm"].as_f64().unwrap() < 0.01, "{v}");
    let f = files::load_calibration(&cal).unwrap();
    let b = f.rotation_centre_body_m.unwrap();
    assert!((b - mounting.rotation_centre_body_m).norm() < 1e-5, "{b}");
    assert!(
        (f.vision.correction.range_scale - scale).abs() < 1e-6,
        "{v}"
    );
    assert!(
        (f.vision.correction.bearing_offset_rad - bearing).abs() < 1e-6,
        "{v}"
    );
    assert!((f.vision.yaw_offset_rad - yaw_offset).abs() < 1e-6, "{v}");
    // A station without truth yaw has no yaw residual.
    assert!(v["stations"][3]["residual_yaw_deg"].is_null());
    assert!(v["stations"][4]["residual_yaw_deg"].as_f64().unwrap().abs() < 1e-5);

    // Eq. 9 alone, on the same stations (recorded with the earlier calibration, as before):
    // the lens's scale stays in the residuals.
    write_earlier();
    let v = ok_json(&run("offset"));
    assert!(v["rms_mm"].as_f64().unwrap() > 0.1, "{v}");
    assert_eq!(v["range_scale"], 1.0);

    // Too few stations, and a missing column, are said plainly.
    let three: String = csv.lines().take(4).map(|l| format!("{l}\n")).collect();
    std::fs::write(d.join("stations.csv"), three).unwrap();
    let e = failure(&run("full"));
    assert!(e.contains("3 stations: at least 4 are needed"), "{e}");
    let cut: String = csv
        .lines()
        .map(|l| {
            l.rsplit_once(',')
                .unwrap()
                .0
                .rsplit_once(',')
                .unwrap()
                .0
                .to_string()
                + "\n"
        })
        .collect();
    std::fs::write(d.join("stations.csv"), cut).unwrap();
    let e = failure(&run("full"));
    assert!(
        e.contains("stations.csv") && e.contains("truth_y_mm"),
        "{e}"
    );
}

/// The stations of `sim --seed 4`'s calibration procedure, as the CSV in `d`, and sim's JSON.
fn simulated_stations(d: &Path) -> (PathBuf, serde_json::Value) {
    let csv = d.join("stations.csv");
    let v = ok_json(&agvloc(&[
        "sim",
        "--seed",
        "4",
        "--duration",
        "2",
        "--write-stations",
        s(&csv),
        "--json",
    ]));
    (csv, v)
}

#[test]
fn the_simulators_stations_give_the_simulators_calibration() {
    // `sim` calibrates its AGV with the library; the same stations through the command (CSV
    // in, TOML out) must give the same result, and a plot of them.
    let d = dir("simulated");
    let (csv, v) = simulated_stations(&d);
    let fitted = &v["calibration"]["fitted"];
    let cal = d.join("calibration.toml");
    let png = d.join("stations.png");
    let out = ok_json(&agvloc(&[
        "calibrate",
        "control-centre",
        "--stations",
        s(&csv),
        "--out",
        s(&cal),
        "--plot",
        s(&png),
        "--json",
    ]));
    assert_eq!(out["stations"].as_array().unwrap().len(), 12);
    let f = files::load_calibration(&cal).unwrap();
    let b = f.rotation_centre_body_m.unwrap() * 1e3;
    let near = |a: f64, b: &serde_json::Value, tol: f64| (a - b.as_f64().unwrap()).abs() < tol;
    assert!(
        near(b[0], &fitted["rotation_centre_body_mm"][0], 1e-3),
        "{b} {fitted}"
    );
    assert!(
        near(b[1], &fitted["rotation_centre_body_mm"][1], 1e-3),
        "{b} {fitted}"
    );
    assert!(
        near(
            f.vision.correction.range_scale,
            &fitted["range_scale"],
            1e-6
        ),
        "{fitted}"
    );
    assert!(near(
        f.vision.yaw_offset_rad.to_degrees(),
        &fitted["yaw_offset_deg"],
        1e-5
    ));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert!(bytes.len() > 10_000, "a plot, not an empty image");
}

/// Records the simulated vision of `rec` as `vision/pose` into an MCAP file.
fn record_vision(rec: &agvloc_mocks::sensors::Recording, path: &Path) {
    record_cameras(rec, path, &[0]);
}

/// [`record_vision`], every pose once per camera of `cameras` (as two cameras' visions would
/// publish it).
fn record_cameras(rec: &agvloc_mocks::sensors::Recording, path: &Path, cameras: &[u32]) {
    use agvloc_bus::payload::{MsgHeader, VisionPose};
    use agvloc_bus::wire::Wire;
    let mut r =
        agvloc_record::Recorder::create(path, agvloc_record::RecorderOptions::default()).unwrap();
    let ch = r
        .add_channel(&agvloc_record::bus_channel("vision/pose").unwrap())
        .unwrap();
    let base = 5_000_000_000u64;
    for (seq, e) in rec.events.iter().enumerate() {
        if let agvloc_mocks::sensors::Reading::Vision { pose, cov, .. } = e.reading {
            let t = base + e.t_ns;
            let h = MsgHeader {
                seq: seq as u64,
                t_event_ns: t,
                t_publish_ns: t + 20_000_000,
            };
            for &camera_id in cameras {
                // Each further camera's mount shakes more: 0.4 mm more, frame by frame.
                let shake = 4e-4 * f64::from(camera_id) * if seq % 2 == 0 { 1.0 } else { -1.0 };
                let p = VisionPose {
                    x_m: pose[0] + shake,
                    y_m: pose[1],
                    yaw_rad: pose[2],
                    covariance: std::array::from_fn(|i| cov[(i / 3, i % 3)]),
                    leds_used: 16,
                    target_id: 1,
                    camera_id,
                    ..VisionPose::default()
                };
                let mut data = h.to_wire();
                data.extend(p.to_wire());
                r.write(ch, t + 20_000_000, t + 20_000_000, data).unwrap();
            }
        }
    }
    r.finish().unwrap();
}

#[test]
fn the_vibration_is_measured_from_a_standstill_recording() {
    use agvloc_mocks::calibration::{calibrated_agv, hall_target, Method, Procedure};
    use agvloc_mocks::sensors::{simulate_with, SensorModel};
    use agvloc_mocks::world::Trajectory;
    let d = dir("vibration");
    let model = SensorModel::default();
    let agv = calibrated_agv(&model, Method::Agvloc, &Procedure::default(), 2).unwrap();
    let standing = Trajectory::standing(Vector3::new(8.83, 0.5, std::f64::consts::PI), 90.0, 2.83);
    let mut rng = agv.rng.clone();
    let rec = simulate_with(
        &standing,
        &hall_target(),
        &[],
        90.0,
        &agv.model,
        &agv.hardware,
        &agv.belief,
        &mut rng,
    );
    let mcap = d.join("standing.mcap");
    record_vision(&rec, &mcap);
    let v = ok_json(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&mcap),
        "--json",
    ]));
    eprintln!("{v}");
    assert_eq!(v["frames"], 2251);
    // The simulator's vibration: half the variance, 0.1 s; the covariance it reports is whole.
    let share = v["correlation_share"].as_f64().unwrap();
    let tau = v["correlation_tau_s"].as_f64().unwrap();
    assert!((share - 0.5).abs() < 0.1 && (tau - 0.1).abs() < 0.03, "{v}");
    assert!(v["vision_vibration_mm"].as_f64().unwrap() < 0.3, "{v}");
    assert!(v["fusion_flags"]
        .as_str()
        .unwrap()
        .contains("--vision-correlation 0."));
    assert!(v["vision_vibration_at_m"].is_null(), "{v}");
    // Told the hall's targets, it says how far from its target the AGV stood: the rotation
    // centre at (6.0, 0.5) m, the target (H1 of the example hall) at the origin.
    let hall = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/targets/example-hall.toml"
    );
    let at = ok_json(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&mcap),
        "--targets",
        hall,
        "--json",
    ]));
    let at_m = at["vision_vibration_at_m"].as_f64().unwrap();
    let h1 = agvloc_fusion::files::load_targets(Path::new(hall))
        .unwrap()
        .sights()[0];
    let want = (nalgebra::Vector2::new(6.0, 0.5) - h1.centre_m).norm();
    assert!((at_m - want).abs() < 0.01, "{at} against {want}");
    assert!(at["fusion_flags"]
        .as_str()
        .unwrap()
        .contains(&format!("--vision-vibration-at-m {at_m:.2}")));

    // Two cameras' poses in one recording are never mixed: it asks which; each camera alone
    // gives its own frames.
    let both = d.join("two-cameras.mcap");
    record_cameras(&rec, &both, &[0, 1]);
    let e = failure(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&both),
    ]));
    assert!(e.contains("--camera"), "{e}");
    let back = ok_json(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&both),
        "--camera",
        "1",
        "--json",
    ]));
    assert_eq!(back["frames"], 2251);
    // Its own poses (it shakes more), for the back chain's flags.
    let (b, f) = (
        back["vision_vibration_mm"].as_f64().unwrap(),
        v["vision_vibration_mm"].as_f64().unwrap(),
    );
    assert!(b > f + 0.1, "back {b} mm, front {f} mm");
    assert_eq!(back["fusion_section"], "[fusion.back]");
    assert!(back["fusion_flags"]
        .as_str()
        .unwrap()
        .starts_with("--back-vision-vibration-mm "));
    let front = ok_json(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&both),
        "--camera",
        "0",
        "--json",
    ]));
    assert_eq!(front["vision_vibration_mm"], v["vision_vibration_mm"]);
    assert_eq!(front["fusion_section"], "[fusion]");
    let e = failure(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&both),
        "--camera",
        "2",
    ]));
    assert!(e.contains("camera"), "{e}");

    // A recording of the AGV driving is refused.
    let driving = agvloc_mocks::sim::kinematic_recording(
        agvloc_mocks::sim::Scenario::PaperKinematic,
        &agv,
        Some(20.0),
    )
    .0;
    let moving = d.join("driving.mcap");
    record_vision(&driving, &moving);
    let e = failure(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&moving),
    ]));
    assert!(e.contains("not standing still"), "{e}");
    // Nor is a file that is not a recording taken for one.
    std::fs::write(d.join("junk.mcap"), b"not an mcap file").unwrap();
    let e = failure(&agvloc(&[
        "calibrate",
        "vibration",
        "--recording",
        s(&d.join("junk.mcap")),
    ]));
    assert!(e.contains("junk.mcap"), "{e}");
}

#[test]
fn a_fit_its_readers_would_refuse_is_not_written_and_the_good_file_stays() {
    // Yaw in radians instead of degrees used to exit 0 and write range_scale 1.92 (RMS
    // 2086 mm), losing the good keys of the file.
    let d = dir("refused");
    let (csv, _) = simulated_stations(&d);
    let cal = d.join("calibration.toml");
    ok_json(&agvloc(&[
        "calibrate",
        "control-centre",
        "--stations",
        s(&csv),
        "--out",
        s(&cal),
        "--json",
    ]));
    let good = std::fs::read(&cal).unwrap();
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let yaw_cols: Vec<usize> = header
        .iter()
        .enumerate()
        .filter(|(_, h)| h.ends_with("yaw_deg"))
        .map(|(i, _)| i)
        .collect();
    assert!(!yaw_cols.is_empty(), "{header:?}");
    let mut radians = vec![header.join(",")];
    for l in lines {
        let mut f: Vec<String> = l.split(',').map(str::to_owned).collect();
        for &i in &yaw_cols {
            if let Ok(v) = f[i].parse::<f64>() {
                f[i] = format!("{}", v.to_radians());
            }
        }
        radians.push(f.join(","));
    }
    let bad = d.join("radians.csv");
    std::fs::write(&bad, radians.join("\n") + "\n").unwrap();
    let out = agvloc(&[
        "calibrate",
        "control-centre",
        "--stations",
        s(&bad),
        "--out",
        s(&cal),
        "--json",
    ]);
    assert!(!out.status.success(), "a nonsense fit must fail");
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("not written"), "{e}");
    assert_eq!(
        std::fs::read(&cal).unwrap(),
        good,
        "the good file is untouched"
    );
}

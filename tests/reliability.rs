//! The reliability findings (docs/reliability.md), each tried the way it was found: as a hostile
//! user would, through the real binary, real processes, real sockets and real files.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::*;
use agvloc_bus::topic::*;
use agvloc_bus::wire::Wire;
use agvloc_bus::{ipc, Bus};
use agvloc_protocols::plc_telegram::{encode, Telegram};
use agvloc_record::{ReadEnd, Reader};
use common::{domain, run, scratch_dir, wait_until, Agvloc};
use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;

fn json_of(out: &std::process::Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim())
        .unwrap_or_else(|e| panic!("not one JSON object ({e}): {text}"))
}

/// The poses of a recording, with their bus sequence numbers, and how it ended.
fn recorded_poses(path: &Path) -> (Vec<(u64, f64)>, ReadEnd) {
    let mut r = Reader::open(path).unwrap();
    let mut out = Vec::new();
    for m in r.by_ref() {
        let m = m.unwrap();
        let j = agvloc_bus::dynamic::to_json(&m.channel.topic, &m.data).unwrap();
        out.push((
            j["header"]["seq"].as_u64().unwrap(),
            j["payload"]["x_m"].as_f64().unwrap(),
        ));
    }
    (out, r.end().clone())
}

/// A recorder killed with SIGKILL (as by a power cut) leaves a file that every reader takes:
/// read while it is being written, read after the kill, recovered into a complete file that the
/// independent Python `mcap` reader decodes. Killed at several points of its life.
#[test]
fn a_recorder_killed_with_sigkill_leaves_a_readable_file() {
    let dir = scratch_dir("sigkill");
    let d = domain("kill");
    let bus = Bus::<ipc::Service>::open(&d, "test-source", Arc::new(MonotonicClock)).unwrap();
    let mut seq = 0u64;
    // Kill points: right after it started, after one batch, after several.
    for (round, batches) in [0usize, 1, 3].into_iter().enumerate() {
        // A publisher of its own each round: no history of the last round's poses.
        let mut poses = bus.publisher::<VisionPoseTopic>().unwrap();
        let file = dir.join(format!("killed-{round}.mcap"));
        let f = file.to_str().unwrap();
        let mut rec = Agvloc::spawn(&d, &["record", "--out", f, "vision/pose"]);
        wait_until("the recorder subscribes", || poses.subscribers() == 1);
        let mut sent = Vec::new();
        for _ in 0..batches {
            // A batch fits the topic's buffer; the next starts once the recorder has put
            // this one on disk, seen by reading the file while it is being written.
            for _ in 0..20 {
                let p = VisionPose {
                    x_m: seq as f64 * 1e-3,
                    covariance: [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-8],
                    ..Default::default()
                };
                let h = poses.publish(seq, &p).unwrap();
                sent.push((h.seq, p.x_m));
                seq += 1;
            }
            wait_until("the batch is on disk, readable while recording", || {
                if !file.exists() {
                    return false;
                }
                let (got, end) = recorded_poses(&file);
                end == ReadEnd::Truncated && got.len() == sent.len()
            });
        }
        rec.child.kill().unwrap(); // SIGKILL
        rec.child.wait().unwrap();
        // The dead recorder's subscriber is cleaned up before the next one is awaited.
        wait_until("the killed recorder is cleaned up", || {
            bus.cleanup_dead_nodes();
            poses.update_connections().unwrap();
            poses.subscribers() == 0
        });
        let (got, end) = recorded_poses(&file);
        assert_eq!(end, ReadEnd::Truncated, "round {round}");
        assert_eq!(
            got, sent,
            "round {round}: everything that was on disk, unchanged"
        );

        // inspect and replay take it and say it is cut short.
        let out = run(&["inspect", f, "--json"]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let j = json_of(&out);
        assert_eq!(j["end"], "truncated");
        assert_eq!(j["messages"], sent.len());

        // --recover writes a complete, indexed file that the Python reader decodes.
        let clean = dir.join(format!("clean-{round}.mcap"));
        let out = run(&["inspect", f, "--recover", clean.to_str().unwrap(), "--json"]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(json_of(&out)["messages"], sent.len());
        let (again, end) = recorded_poses(&clean);
        assert_eq!((again, end), (sent.clone(), ReadEnd::Complete));
        let py = Command::new("python3")
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/python/read_recording.py"
            ))
            .arg(&clean)
            .output()
            .expect("python3 runs");
        assert!(
            py.status.success(),
            "python reader: {}",
            String::from_utf8_lossy(&py.stderr)
        );
        let pyj: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
        let n = pyj["vision/pose"].as_array().map_or(0, |a| a.len());
        assert_eq!(n, sent.len(), "round {round}");
    }
}

/// A flipped bit inside a recording costs the chunk it hits, not the chunks after it.
#[test]
fn inspect_and_replay_skip_a_damaged_chunk_and_say_so() {
    let dir = scratch_dir("bitflip");
    let path = dir.join("long.mcap");
    let mut rec = agvloc_record::Recorder::create(
        &path,
        agvloc_record::RecorderOptions {
            flush_interval_ns: 1_000_000_000,
            ..Default::default()
        },
    )
    .unwrap();
    let ch = rec
        .add_channel(&agvloc_record::bus_channel("imu/sample").unwrap())
        .unwrap();
    let n = 600u64;
    for k in 0..n {
        let t = 1_000_000_000 + k * 16_666_667;
        let mut bytes = MsgHeader {
            seq: k,
            t_event_ns: t,
            t_publish_ns: t,
        }
        .to_wire();
        let s = ImuSample {
            yaw_rate_radps: (k as f64 * 0.37).sin(),
            counter: k as u32,
            ..Default::default()
        };
        agvloc_bus::wire::WireField::put(&s, &mut bytes);
        rec.write(ch, t, t, bytes).unwrap();
    }
    rec.finish().unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x10;
    let bad = dir.join("flipped.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let out = run(&["inspect", bad.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j = json_of(&out);
    assert_eq!(j["damage"]["bad_chunks"], 1, "{j}");
    let kept = j["messages"].as_u64().unwrap();
    // One chunk is about a second: 60 samples.
    assert!(kept < n && kept >= n - 70, "{kept} of {n} survived");
    assert_eq!(
        j["channels"]["imu/sample"]["last_log_ns"],
        1_000_000_000 + (n - 1) * 16_666_667
    );
}

/// Empty files, `/dev/null` and files that are not MCAP are refused, with a nonzero exit.
#[test]
fn empty_and_foreign_files_are_not_recordings() {
    let dir = scratch_dir("empty");
    let empty = dir.join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    for f in [empty.to_str().unwrap(), "/dev/null"] {
        for cmd in [&["inspect", f][..], &["replay", f, "--speed", "0"]] {
            let out = run(cmd);
            assert!(!out.status.success(), "{cmd:?} must fail");
            let e = String::from_utf8_lossy(&out.stderr);
            assert!(e.contains(f) && e.contains("not a recording"), "{e}");
        }
    }
}

/// `record --duration-s NaN` used to overwrite its output with an empty file and exit 0.
#[test]
fn a_bad_number_is_refused_before_anything_is_touched() {
    let dir = scratch_dir("nanargs");
    let keep = dir.join("keep.mcap");
    std::fs::write(&keep, b"precious").unwrap();
    let out = run(&[
        "record",
        "--out",
        keep.to_str().unwrap(),
        "--duration-s",
        "NaN",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert_eq!(std::fs::read(&keep).unwrap(), b"precious");
    // A NaN limit used to switch the check off (1e30 m/s accepted).
    for args in [
        &["plc", "monitor", "--max-speed-mps", "NaN", "--json"][..],
        &["plc", "monitor", "--max-steer-deg", "inf", "--json"],
        &["calibrate", "target", "--max-residual-mm", "NaN", "--json"],
        &[
            "platform",
            "--port",
            "/nonexistent",
            "goto",
            "10",
            "--tolerance-deg",
            "NaN",
        ],
        &["fusion", "--rate-hz=-inf", "--json"],
        &["replay", "x.mcap", "--speed", "NaN", "--json"],
    ] {
        let out = run(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let msg = if args.contains(&"--json") {
            json_of(&out)["error"]["message"]
                .as_str()
                .unwrap()
                .to_owned()
        } else {
            String::from_utf8_lossy(&out.stderr).into_owned()
        };
        assert!(msg.contains("finite"), "{args:?}: {msg}");
    }
}

/// `--json` prints one JSON object also when the command fails.
#[test]
fn json_errors_are_one_json_object() {
    let out = run(&["inspect", "/nonexistent/file.mcap", "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let j = json_of(&out);
    assert!(j["error"]["message"]
        .as_str()
        .unwrap()
        .contains("/nonexistent/file.mcap"));
    assert!(j["error"]["causes"].as_array().unwrap().len() >= 2);
}

/// A closed stdout (`| head -1`) ends a command quietly instead of with a panic.
#[test]
fn a_closed_stdout_is_not_a_panic() {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader); // every write now fails with EPIPE
    let out = Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args(["sim", "--duration", "5"])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(out.status.success(), "{err}");
}

/// An `agv.toml` with a typo (1e300 mm) or in metres is refused with a hint, instead of
/// giving NaN twists marked valid.
#[test]
fn implausible_wheel_geometry_is_refused() {
    let dir = scratch_dir("geometry");
    let wheels = |fl_x: &str, scale: f64| {
        format!(
            "[[wheel]]\nname = \"FL\"\nx_mm = {fl_x}\ny_mm = {}\n\
             [[wheel]]\nname = \"FR\"\nx_mm = {}\ny_mm = {}\n\
             [[wheel]]\nname = \"RL\"\nx_mm = {}\ny_mm = {}\n\
             [[wheel]]\nname = \"RR\"\nx_mm = {}\ny_mm = {}\n",
            800.0 * scale,
            2000.0 * scale,
            -800.0 * scale,
            -2000.0 * scale,
            800.0 * scale,
            -2000.0 * scale,
            -800.0 * scale
        )
    };
    for (name, text, hint) in [
        ("typo.toml", wheels("1e300", 1.0), "millimetres"),
        ("metres.toml", wheels("2.0", 0.001), "metres"),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        let out = run(&[
            "plc",
            "monitor",
            "--listen",
            "udp://127.0.0.1:0",
            "--geometry",
            p.to_str().unwrap(),
            "--count",
            "1",
        ]);
        assert!(!out.status.success());
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains(name) && e.contains(hint), "{e}");
    }
}

/// One silent TCP client used to block the PLC for as long as it stayed connected; the
/// newest connection is served now.
#[test]
fn a_silent_tcp_client_does_not_block_the_plc() {
    let mut mon = Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args([
            "plc",
            "monitor",
            "--listen",
            "tcp://127.0.0.1:0",
            "--count",
            "5",
            "--json",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .stdin(Stdio::null())
        .spawn()
        .unwrap();
    let _watchdog = common::Watchdog::guard(mon.id());
    let mut err = BufReader::new(mon.stderr.take().unwrap());
    let mut line = String::new();
    err.read_line(&mut line).unwrap();
    let addr = line
        .split_whitespace()
        .nth(2)
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_owned();
    // The idler connects first and never sends a byte.
    let idler = std::net::TcpStream::connect(&addr).unwrap();
    let mut plc = std::net::TcpStream::connect(&addr).unwrap();
    // Sent at once, so their PLC times lie within the backlog limit of one read.
    for k in 0..5u32 {
        let t = Telegram {
            seq: k,
            plc_time_ms: 1_000 + 50 * k,
            ..Default::default()
        };
        plc.write_all(&encode(&t)).unwrap();
    }
    let out = mon.wait_with_output().unwrap();
    drop(idler);
    assert!(out.status.success());
    let j = json_of(&out);
    assert_eq!(j["telegrams"].as_array().unwrap().len(), 5, "{j}");
    assert!(j["connections"]["superseded"].as_u64().unwrap() >= 1, "{j}");
}

/// A recording whose channel carries another topic's schema is refused by replay, instead of
/// publishing bytes laid out for another type.
#[test]
fn replay_refuses_a_channel_with_another_topics_schema() {
    let dir = scratch_dir("schema");
    let path = dir.join("mixed.mcap");
    let mut rec =
        agvloc_record::Recorder::create(&path, agvloc_record::RecorderOptions::default()).unwrap();
    let mut channel = agvloc_record::bus_channel("imu/sample").unwrap();
    channel.topic = "vision/pose".to_owned();
    let ch = rec.add_channel(&channel).unwrap();
    let mut bytes = MsgHeader::default().to_wire();
    agvloc_bus::wire::WireField::put(&ImuSample::default(), &mut bytes);
    rec.write(ch, 10, 10, bytes).unwrap();
    rec.finish().unwrap();
    let d = domain("schema");
    let out = Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args([
            "--domain",
            &d,
            "replay",
            path.to_str().unwrap(),
            "--speed",
            "0",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("agvloc.ImuSample") && e.contains("vision/pose"),
        "{e}"
    );
}

/// `bus list` used to show a `kill -9`'d publisher's topics until another process opened
/// them: it cleans up dead nodes before listing now.
#[test]
fn bus_list_forgets_a_killed_publisher() {
    let d = domain("deadlist");
    let list = |d: &str| {
        let out = run(&["--domain", d, "bus", "list", "--json"]);
        assert!(out.status.success());
        json_of(&out)["topics"].as_array().unwrap().len()
    };
    let mut sim = Agvloc::spawn(&d, &["sim", "--realtime"]);
    wait_until("the simulation's topics are listed", || list(&d) > 0);
    sim.child.kill().unwrap(); // SIGKILL: no chance to close its ports
    sim.child.wait().unwrap();
    assert_eq!(list(&d), 0, "a dead process's topics are not listed");
}

/// A command that does not loop used to ignore SIGTERM (the stop handler swallowed it) and run
/// on for minutes; now the signal ends it.
#[test]
fn sigterm_ends_a_long_computation() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_agvloc"))
        .args(["sim", "--duration", "100000", "--json"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let watchdog = common::Watchdog::guard(child.id());
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let status = child.wait().unwrap();
    watchdog.disarm();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(15), "ended by the signal: {status:?}");
}

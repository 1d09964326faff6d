//! `agvloc sim --record F.mcap`: a simulated run as the live stack would see it on the bus —
//! `odometry/twist`, `imu/sample`, `vision/pose`, `platform/state` with their headers (event
//! time, publish time = when the pipeline delivers it) — plus the ground truth (`sim/truth`,
//! JSON) and agvloc's own poses of the run (`sim/agvloc`, a `fusion/pose`), so that any other
//! estimator can be scored on the same data, and `agvloc replay` + `agvloc fusion` with the
//! flags it prints give agvloc's row bit for bit (docs/recording.md).

use agvloc_bus::payload::{ImuSample, MsgHeader, PlatformState};
use agvloc_bus::wire::Wire;
use agvloc_fusion::kinematics::{solve, OdometryConfig};
use agvloc_fusion::node::FusionCore;
use agvloc_mocks::calibration::Agv;
use agvloc_mocks::sensors::Reading;
use agvloc_mocks::sim::{
    arrival_ns, chain_settings, hall_recording, kinematic_recording, merge_rank, twist_message,
    Pipelines, Scenario,
};
use agvloc_record::{bus_channel, Channel, Recorder, RecorderOptions, Schema};
use agvloc_runtime::convert::{pose_payload, vision_payload};
use anyhow::{bail, Context};
use std::collections::BTreeMap;
use std::path::Path;

/// The recording's clock starts here (ns), a whole number of the node's 60 Hz output periods
/// (16 666 667 ns) so that its outputs fall where the simulator's do.
pub const BASE_NS: u64 = 60_000 * 16_666_667;
/// The ground truth's topic and its rate.
pub const TRUTH_TOPIC: &str = "sim/truth";
/// agvloc's own poses of the run.
pub const AGVLOC_TOPIC: &str = "sim/agvloc";
const TRUTH_EVERY_MS: usize = 10;

/// What was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Recorded {
    /// The file.
    pub path: String,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// The `agvloc fusion` flags that run agvloc's node as the simulator did.
    pub fusion_flags: Vec<String>,
}

fn truth_channel() -> Channel {
    let schema = serde_json::json!({
        "title": "agvloc.SimTruth",
        "description": "The simulated AGV's true control-centre pose (docs/recording.md)",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer", "description": "time on the recording's clock (the headers' t_event_ns), ns"},
            "x_m": {"type": "number"},
            "y_m": {"type": "number"},
            "yaw_rad": {"type": "number"}
        },
        "required": ["t_ns", "x_m", "y_m", "yaw_rad"]
    });
    Channel {
        topic: TRUTH_TOPIC.into(),
        message_encoding: "json".into(),
        metadata: BTreeMap::from([("source".into(), "sim".into())]),
        schema: Some(Schema {
            name: "agvloc.SimTruth".into(),
            encoding: "jsonschema".into(),
            data: schema.to_string().into_bytes(),
        }),
    }
}

/// Writes the run of `scenario` on `agv` to `path` (atomically: a temporary file renamed).
pub fn record(
    path: &Path,
    scenario: Scenario,
    agv: &Agv,
    back: Option<&Agv>,
    duration_s: Option<f64>,
) -> anyhow::Result<Recorded> {
    if scenario == Scenario::PaperStatic {
        bail!(
            "--record writes a driving scenario: paper-kinematic, target-loss, paper-hard or a \
             long path"
        );
    }
    let back = back.filter(|_| scenario.is_long_path());
    let (rec, _) = match back {
        Some(_) => hall_recording(scenario, agv, back, duration_s),
        None => kinematic_recording(scenario, agv, duration_s),
    };
    let mut pipelines = Pipelines::for_agv(agv);
    pipelines.back = back.map(chain_settings);
    let odometry = OdometryConfig::default();
    // In the order the fusion node merges them: publish time, then topic rank.
    let mut schedule: Vec<_> = rec
        .events
        .iter()
        .map(|e| (arrival_ns(e, &pipelines), merge_rank(&e.reading), e))
        .collect();
    schedule.sort_by_key(|s| (s.0, s.1));

    let tmp = path.with_extension("mcap.partial");
    let mut w = Recorder::create(&tmp, RecorderOptions::default())
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    let topics = [
        "odometry/twist",
        "imu/sample",
        "vision/pose",
        "platform/state",
    ];
    let mut ids = Vec::new();
    for t in topics {
        ids.push(w.add_channel(&bus_channel(t)?)?);
    }
    let truth_id = w.add_channel(&truth_channel())?;
    let mut agvloc_channel = bus_channel("fusion/pose")?;
    agvloc_channel.topic = AGVLOC_TOPIC.into();
    agvloc_channel
        .metadata
        .insert("source".into(), "sim".into());
    let agvloc_id = w.add_channel(&agvloc_channel)?;
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut seq = [0u64; 5];
    let mut node = FusionCore::new(pipelines.agvloc_node(rec.mounting));
    let mut truth_k = 0usize;
    for (arrival, _, e) in schedule {
        let t_event = BASE_NS + e.t_ns;
        let t_publish = BASE_NS + arrival;
        // The truth up to now, every 10 ms (written at its own time).
        while truth_k < rec.truth.len() && (rec.truth[truth_k].t_s * 1e9) as u64 <= e.t_ns {
            let s = &rec.truth[truth_k];
            let t = BASE_NS + (s.t_s * 1e9).round() as u64;
            let body = serde_json::json!({
                "t_ns": t, "x_m": s.pose[0], "y_m": s.pose[1], "yaw_rad": s.pose[2],
            });
            w.write(truth_id, t, t, body.to_string().into_bytes())?;
            *counts.entry(TRUTH_TOPIC.into()).or_default() += 1;
            truth_k += TRUTH_EVERY_MS;
        }
        let (i, body, message) = match e.reading {
            Reading::Wheels {
                steer_rad,
                speed_mps,
            } => {
                let o = solve(&rec.geometry, steer_rad, speed_mps, &odometry);
                let p = agvloc_plc::twist_payload(&o, false);
                (0, p.to_wire(), twist_message(t_event, &o))
            }
            Reading::YawRate(w) => {
                let p = ImuSample {
                    yaw_rate_radps: w,
                    ..ImuSample::default()
                };
                let m = agvloc_fusion::node::Message::YawRate {
                    t_ns: t_event,
                    omega_radps: w,
                };
                (1, p.to_wire(), Some(m))
            }
            Reading::Vision {
                frame,
                camera,
                target,
                pose,
                cov,
            } => {
                let p = simulated_vision(frame, camera, target, &pose, &cov);
                let m = agvloc_runtime::convert::vision_message(t_event, &p, &rec.placements);
                (2, p.to_wire(), Some(m))
            }
            Reading::Platform(a) => (3, simulated_head(a).to_wire(), None),
        };
        let header = MsgHeader {
            seq: seq[i],
            t_event_ns: t_event,
            t_publish_ns: t_publish,
        };
        seq[i] += 1;
        let mut bytes = header.to_wire();
        bytes.extend_from_slice(&body);
        w.write(ids[i], t_publish, t_publish, bytes)?;
        *counts.entry(topics[i].into()).or_default() += 1;
        // agvloc's own pose, as the node publishes it (stamped when its input arrived).
        if let Some(m) = message {
            if let Ok(Some(est)) = node.push(m) {
                let header = MsgHeader {
                    seq: seq[4],
                    t_event_ns: est.t_ns,
                    t_publish_ns: t_publish,
                };
                seq[4] += 1;
                let mut bytes = header.to_wire();
                bytes.extend_from_slice(&pose_payload(&est, 16).to_wire());
                w.write(agvloc_id, t_publish, t_publish, bytes)?;
                *counts.entry(AGVLOC_TOPIC.into()).or_default() += 1;
            }
        }
    }
    w.finish()?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    Ok(Recorded {
        path: path.display().to_string(),
        messages: counts,
        fusion_flags: pipelines
            .agvloc_flags(rec.mounting)
            .into_iter()
            .chain(rec.placements.iter().flat_map(|t| {
                [
                    "--placement".to_owned(),
                    format!(
                        "{},{},{},{}",
                        t.id, t.centre_m[0], t.centre_m[1], t.normal_rad
                    ),
                ]
            }))
            .collect(),
    })
}

/// The `vision/pose` a simulated vision reading (`Reading::Vision`) is published as, by `sim
/// --record` and `sim --realtime` alike: its frame, camera and target, 16 LEDs.
pub(super) fn simulated_vision(
    frame: u64,
    camera: u8,
    target: u16,
    pose: &nalgebra::Vector3<f64>,
    cov: &nalgebra::Matrix3<f64>,
) -> agvloc_bus::payload::VisionPose {
    vision_payload(
        pose,
        cov,
        16,
        frame as u32,
        u32::from(target),
        u32::from(camera),
    )
}

/// The `platform/state` of a simulated head reading of `angle_rad` (still, no faults).
pub(super) fn simulated_head(angle_rad: f64) -> PlatformState {
    let deg = angle_rad.to_degrees().rem_euclid(360.0);
    PlatformState {
        angle_deg: deg,
        target_angle_deg: deg,
        moving: 0,
        faults: 0,
    }
}

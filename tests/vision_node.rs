//! The vision node (`agvloc vision`) in its own process on the real bus: fed rendered frames on
//! `camera/frame` and a turning platform on `platform/state`, it publishes on `vision/pose`
//! exactly what the library's `VisionCore` computes from the same messages (bit for bit), and
//! that is where the camera really was.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use agvloc_bus::clock::MonotonicClock;
use agvloc_bus::payload::{FrameHeader, PlatformState, PIXEL_FORMAT_MONO8};
use agvloc_bus::topic::{PlatformStateTopic, VisionBlobsTopic, VisionPoseTopic};
use agvloc_bus::{ipc, Bus};
use agvloc_fusion::blobs::Image;
use agvloc_fusion::camera::Camera;
use agvloc_fusion::pnp::Pose;
use agvloc_fusion::sr_cdkf::wrap;
use agvloc_fusion::target::Target;
use agvloc_fusion::vision::{Calibration, VisionConfig};
use agvloc_fusion::vision_node::VisionCore;
use agvloc_mocks::render::{render, RenderConfig};
use common::{domain, wait_until, Agvloc};
use nalgebra::Vector3;
use std::sync::Arc;

const FRAMES: u64 = 16;
const MS: u64 = 1_000_000;

/// The camera at frame `k`: 6 m in front of the target, moving sideways at 0.2 m/s.
fn camera_at(t_ns: u64) -> Pose {
    let t = t_ns as f64 * 1e-9;
    let target = Target::default();
    Pose::looking(
        Vector3::new(6.0, -0.3 + 0.2 * t, target.centre_m[2]),
        std::f64::consts::PI,
        0.0,
        0.0,
    )
}

/// The platform turning at 2°/s from 20°, in degrees.
fn platform_deg(t_ns: u64) -> f64 {
    20.0 + 2.0 * t_ns as f64 * 1e-9
}

#[test]
fn the_node_publishes_what_the_library_computes_and_where_the_camera_was() {
    let camera = Camera::default();
    let target = Target::default();
    // Frame k exposed at 40k + 20 ms; the platform read at 40k ms (and once more at the end).
    let frame_t = |k: u64| 40 * MS * k + 20 * MS;
    let reading_t = |k: u64| 40 * MS * k;
    let frames: Vec<Vec<u8>> = (0..FRAMES)
        .map(|k| {
            let config = RenderConfig {
                seed: k,
                ..RenderConfig::default()
            };
            render(&camera, &target, &camera_at(frame_t(k)), &config).pixels
        })
        .collect();

    // The reference: the library fed the same messages in the same order.
    let mut reference = VisionCore::new(
        camera,
        target.clone(),
        Calibration::default(),
        VisionConfig::default(),
        0.01f64.to_radians(),
    );
    let mut expected = Vec::new();
    let base = 1_000_000_000_000u64;
    for k in 0..FRAMES {
        expected.extend(
            reference.platform(base + reading_t(k), platform_deg(reading_t(k)).to_radians()),
        );
        let img = Image::new(
            camera.width as usize,
            camera.height as usize,
            &frames[k as usize],
        )
        .unwrap();
        expected.extend(reference.frame(base + frame_t(k), &img));
    }
    expected.extend(reference.platform(
        base + reading_t(FRAMES),
        platform_deg(reading_t(FRAMES)).to_radians(),
    ));
    assert_eq!(expected.len(), FRAMES as usize);

    let d = domain("vision");
    let bus = Bus::<ipc::Service>::open(&d, "test-sources", Arc::new(MonotonicClock)).unwrap();
    let mut frame_pub = bus
        .frame_publisher((camera.width * camera.height) as usize)
        .unwrap();
    let mut platform = bus.publisher::<PlatformStateTopic>().unwrap();
    let poses = bus.subscriber::<VisionPoseTopic>().unwrap();
    let blobs = bus.subscriber::<VisionBlobsTopic>().unwrap();
    let count = FRAMES.to_string();
    let mut node = Agvloc::spawn(&d, &["vision", "--count", &count, "--json"]);
    wait_until("the node subscribes", || {
        frame_pub.subscribers() == 1 && platform.subscribers() == 1
    });
    let mut got = Vec::new();
    let mut got_blobs = 0;
    let send_reading = |platform: &mut agvloc_bus::Publisher<ipc::Service, PlatformStateTopic>,
                        t: u64| {
        // A head following by speed: sent nowhere, its state gives its own angle as the
        // target (as the platform node publishes it).
        let s = PlatformState {
            angle_deg: platform_deg(t),
            target_angle_deg: platform_deg(t),
            ..PlatformState::default()
        };
        platform.publish(base + t, &s).unwrap();
    };
    send_reading(&mut platform, reading_t(0));
    for k in 0..FRAMES {
        let mut h = FrameHeader {
            width: camera.width,
            height: camera.height,
            pixel_format: PIXEL_FORMAT_MONO8,
            exposure_us: 300.0,
            ..FrameHeader::default()
        };
        h.msg.t_event_ns = base + frame_t(k);
        frame_pub.publish(h, &frames[k as usize]).unwrap();
        // The reading after the exposure completes the frame: wait for its pose before the
        // next frame (the topic keeps only the newest two frames).
        send_reading(&mut platform, reading_t(k + 1));
        wait_until("the frame's pose", || {
            while let Some(m) = poses.receive().unwrap() {
                got.push(m);
            }
            while blobs.receive().unwrap().is_some() {
                got_blobs += 1;
            }
            got.len() as u64 > k
        });
    }
    assert!(node.wait_success());
    let counters = node.next_json();
    assert_eq!(counters["poses"], FRAMES);
    assert_eq!(counters["tracked"], FRAMES - 1, "{counters}");
    assert_eq!(got_blobs, FRAMES);
    assert_eq!(got.len() as u64, FRAMES);

    for (k, (m, e)) in got.iter().zip(&expected).enumerate() {
        let fix = e.fix.as_ref().unwrap();
        // Bit for bit the library's.
        assert_eq!(m.header.t_event_ns, e.t_ns);
        assert_eq!(m.payload.x_m.to_bits(), fix.pose[0].to_bits(), "frame {k}");
        assert_eq!(m.payload.y_m.to_bits(), fix.pose[1].to_bits(), "frame {k}");
        assert_eq!(
            m.payload.yaw_rad.to_bits(),
            fix.pose[2].to_bits(),
            "frame {k}"
        );
        assert_eq!(m.payload.leds_used, 16);
        // And where the camera was (its centre is the rotation centre here), the AGV's yaw
        // the optical axis's less the platform's angle interpolated to the exposure.
        let truth = camera_at(e.t_ns - base);
        let c = truth.camera_centre();
        let err = ((m.payload.x_m - c[0]).powi(2) + (m.payload.y_m - c[1]).powi(2)).sqrt();
        assert!(err < 3e-3, "frame {k}: {err} m");
        let yaw = truth.optical_axis_yaw() - platform_deg(e.t_ns - base).to_radians();
        assert!(wrap(m.payload.yaw_rad - yaw).abs() < 2e-4, "frame {k}");
    }
}

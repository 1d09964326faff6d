//! The nodes reached directly, as library code: messages published on a bus of the test's own,
//! the node stepped with the time the test gives, its outputs read back.

// A test may panic: that is how it fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agvloc_bus::clock::{Clock, MonotonicClock};
use agvloc_bus::payload::{
    Health, ImuSample, OdometryTwist, VisionPose, HEALTH_FAULT, HEALTH_OK, STATE_FAULT,
    STATE_TRACKING,
};
use agvloc_bus::topic::{
    Chain, FusionPoseTopic, HealthTopic, ImuSampleTopic, OdometryTwistTopic, VisionPoseTopic,
};
use agvloc_bus::{ipc, Bus};
use agvloc_runtime::config::FusionSection;
use agvloc_runtime::nodes::fusion::FusionNode;
use agvloc_runtime::supervisor::SUPERVISOR_NODE;
use agvloc_runtime::{Node, Step};
use std::sync::Arc;

#[path = "../../tests/common/scratch.rs"]
mod scratch;

fn bus(domain: &str, name: &str) -> Bus<ipc::Service> {
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock);
    Bus::open(domain, name, clock).unwrap()
}

/// Steps `node` until it has released everything: the host time it is given advances 50 ms a
/// step, so that the reorder window sees the input go quiet.
fn settle(node: &mut FusionNode, now_ns: &mut u64) {
    let mut idle = 0;
    for _ in 0..1000 {
        *now_ns += 50_000_000;
        if node.step(*now_ns).unwrap() == Step::Idle {
            idle += 1;
            if idle == 3 {
                return;
            }
        }
    }
    panic!("the fusion node never went idle");
}

#[test]
fn the_fusion_node_fuses_on_message_time_and_marks_poses_while_the_system_is_in_fault() {
    let domain = format!("rtnodes{}", std::process::id());
    let src = bus(&domain, "source");
    let mut vision = src.publisher::<VisionPoseTopic>().unwrap();
    let mut twist = src.publisher::<OdometryTwistTopic>().unwrap();
    let mut imu = src.publisher::<ImuSampleTopic>().unwrap();
    let mut health = src.publisher::<HealthTopic>().unwrap();
    let out = src.subscriber::<FusionPoseTopic>().unwrap();

    // The rotation centre at the control centre: the pose out is the vision's pose.
    let config = FusionSection {
        rotation_centre_mm: Some([0.0, 0.0]),
        ..FusionSection::default()
    }
    .node_config(std::path::Path::new("."))
    .unwrap();
    let node_bus = bus(&domain, "fusion");
    let mut node = FusionNode::new(&node_bus, config, None, agvloc_bus::Delivery::Live).unwrap();
    let mut now = 0u64;

    // The AGV standing at (4, 2) m, yaw 30°: two seconds of 50 Hz IMU, 10 Hz odometry and
    // 10 Hz vision, stamped on message time from 1 s.
    let (x, y, yaw) = (4.0, 2.0, 30f64.to_radians());
    let mut feed = |from_ms: u64, to_ms: u64| {
        for ms in (from_ms..to_ms).step_by(20) {
            let t = 1_000_000_000 + ms * 1_000_000;
            imu.publish(t, &ImuSample::default()).unwrap();
            if ms % 100 == 0 {
                let cov = [1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4];
                twist
                    .publish(
                        t,
                        &OdometryTwist {
                            covariance: cov,
                            ..Default::default()
                        },
                    )
                    .unwrap();
                let vcov = [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-6];
                vision
                    .publish(
                        t,
                        &VisionPose {
                            x_m: x,
                            y_m: y,
                            yaw_rad: yaw,
                            covariance: vcov,
                            leds_used: 16,
                            ..Default::default()
                        },
                    )
                    .unwrap();
            }
        }
    };
    feed(0, 2000);
    settle(&mut node, &mut now);
    let mut poses = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        poses.push(m);
    }
    // 10 Hz of message time over two seconds (the first comes once the filter has a fix).
    assert!((15..=21).contains(&poses.len()), "{} poses", poses.len());
    for p in &poses {
        let q = &p.payload;
        assert_eq!(q.state, STATE_TRACKING, "{q:?}");
        assert!(
            (q.x_m - x).abs() < 1e-3 && (q.y_m - y).abs() < 1e-3,
            "{q:?}"
        );
        assert!((q.yaw_rad - yaw).abs() < 1e-4, "{q:?}");
        assert_eq!(q.leds_used, 16);
    }
    // On message time: one pose every 100 ms of event time, whatever the speed of the feed.
    for w in poses.windows(2) {
        assert_eq!(w[1].header.t_event_ns - w[0].header.t_event_ns, 100_000_000);
    }

    // The supervisor declares the system in fault: every pose says so.
    let report = |status| Health {
        status,
        ..Health::named(SUPERVISOR_NODE)
    };
    health
        .publish(src.clock().now_ns(), &report(HEALTH_FAULT))
        .unwrap();
    feed(2000, 3000);
    settle(&mut node, &mut now);
    let mut faulted = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        faulted.push(m.payload);
    }
    assert!(!faulted.is_empty());
    assert!(
        faulted.iter().all(|p| p.state == STATE_FAULT),
        "{faulted:?}"
    );
    assert_eq!(node.fusion_counters().fault_poses, faulted.len() as u64);

    // And well again.
    health
        .publish(src.clock().now_ns(), &report(HEALTH_OK))
        .unwrap();
    feed(3000, 3500);
    settle(&mut node, &mut now);
    let mut after = Vec::new();
    while let Some(m) = out.receive().unwrap() {
        after.push(m.payload);
    }
    assert!(!after.is_empty() && after.iter().all(|p| p.state == STATE_TRACKING));
    assert_eq!(node.counters().errors, 0);
}

/// Steps `node` at increasing host times until `done` holds (at most 5000 steps).
fn step_until(node: &mut dyn Node, mut done: impl FnMut() -> bool) {
    let clock = MonotonicClock;
    for _ in 0..5000 {
        if done() {
            return;
        }
        if let Step::Wait(d) = node.step(clock.now_ns()).unwrap() {
            std::thread::sleep(d.min(std::time::Duration::from_millis(10)));
        }
    }
    assert!(done(), "the node never got there");
}

#[test]
fn the_plc_node_turns_telegrams_into_wheels_and_the_twist_they_say() {
    use agvloc_bus::topic::{OdometryTwistTopic, PlcWheelsTopic, RawPlcTopic};
    use agvloc_fusion::kinematics::Twist;
    use agvloc_mocks::faults::FaultPlan;
    use agvloc_mocks::plc::SimPlc;
    use agvloc_plc::receiver::Listen;
    use agvloc_protocols::plc_telegram::{encode, Limits};
    use agvloc_runtime::nodes::plc::{PlcLink, PlcNode};

    let domain = format!("rtplc{}", std::process::id());
    let b = bus(&domain, "plc");
    let mut geometry_text = String::new();
    for (name, x, y) in [
        ("FL", 2000, 800),
        ("FR", 2000, -800),
        ("RL", -2000, 800),
        ("RR", -2000, -800),
    ] {
        geometry_text += &format!("[[wheel]]\nname = \"{name}\"\nx_mm = {x}.0\ny_mm = {y}.0\n");
    }
    let geometry = agvloc_plc::geometry::parse(&geometry_text, "agv.toml").unwrap();
    let receiver = "udp://127.0.0.1:0"
        .parse::<Listen>()
        .unwrap()
        .bind()
        .unwrap();
    let to = receiver.local_addr().unwrap();
    let link = PlcLink::new(receiver, Limits::default(), Arc::new(MonotonicClock));
    let mut node = PlcNode::new(&b, link, Some(geometry), None).unwrap();
    let wheels = b.subscriber::<PlcWheelsTopic>().unwrap();
    let twists = b.subscriber::<OdometryTwistTopic>().unwrap();
    let raw = b.slice_subscriber::<RawPlcTopic>().unwrap();

    let sim = SimPlc::new(geometry, FaultPlan::none());
    let twist = Twist {
        vx_mps: 0.4,
        vy_mps: 0.1,
        omega_radps: 3f64.to_radians(),
    };
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let (mut got_wheels, mut got_twists, mut got_raw) = (0, Vec::new(), 0);
    for k in 0..10u64 {
        socket
            .send_to(&encode(&sim.telegram(k, twist)), to)
            .unwrap();
        step_until(&mut node, || {
            while wheels.receive().unwrap().is_some() {
                got_wheels += 1;
            }
            while let Some(m) = twists.receive().unwrap() {
                got_twists.push(m.payload);
            }
            while raw.receive().unwrap().is_some() {
                got_raw += 1;
            }
            got_wheels == k + 1
        });
    }
    assert_eq!((got_wheels, got_raw), (10, 10));
    assert_eq!(got_twists.len(), 10);
    for t in &got_twists {
        assert!(
            (t.vx_mps - 0.4).abs() < 1e-3 && (t.vy_mps - 0.1).abs() < 1e-3,
            "{t:?}"
        );
        assert!((t.omega_radps - 3f64.to_radians()).abs() < 1e-4, "{t:?}");
    }
    let c = node.counters();
    assert_eq!((c.messages_in, c.errors, c.connected), (10, 0, true));
    // The PLC goes quiet: a second of (given) host time later the link is reported away.
    let now = MonotonicClock.now_ns();
    node.step(now).unwrap();
    assert!(node.counters().connected);
    node.step(now + 1_500_000_000).unwrap();
    assert!(
        !node.counters().connected,
        "a silent PLC is a fault of the link"
    );
}

#[test]
fn the_vision_node_publishes_what_its_core_computes_from_the_same_frame() {
    vision_node_of(Chain::Front);
}

#[test]
fn a_back_chain_vision_node_takes_the_back_topics_and_says_camera_1() {
    vision_node_of(Chain::Back);
}

/// The vision node of `chain`: the frame and the head's angle on the chain's topics in, the
/// core's pose out on `vision/pose` with the chain's camera id, its blobs on the chain's
/// `vision/blobs` (and nothing on the other chain's).
fn vision_node_of(chain: Chain) {
    use agvloc_bus::payload::{FrameHeader, MsgHeader, PlatformState, PIXEL_FORMAT_MONO8};
    use agvloc_bus::topic::{
        CameraFrameTopic, PlatformStateTopic, SliceTopic, Topic, VisionBlobsTopic,
    };
    use agvloc_bus::Delivery;
    use agvloc_fusion::blobs::Image;
    use agvloc_fusion::camera::Camera;
    use agvloc_fusion::pnp::Pose;
    use agvloc_fusion::target::Target;
    use agvloc_mocks::render::{render, RenderConfig};
    use agvloc_runtime::config::VisionSection;
    use agvloc_runtime::nodes::vision::VisionNode;
    use nalgebra::Vector3;

    let domain = format!("rtvision{}{}", chain.camera_id(), std::process::id());
    let b = bus(&domain, "vision");
    let setup = VisionSection::default()
        .setup(std::path::Path::new("."))
        .unwrap();
    let mut node = VisionNode::new(&b, setup.core(), None, chain).unwrap();
    assert_eq!(node.name(), chain.node("vision"));
    let mut reference = setup.core();
    let mut frames = b
        .slice_publisher_at::<CameraFrameTopic>(
            chain.topic(CameraFrameTopic::NAME),
            8 << 20,
            Delivery::Live,
            1,
        )
        .unwrap();
    let mut platform = b
        .publisher_at::<PlatformStateTopic>(chain.topic(PlatformStateTopic::NAME), Delivery::Live)
        .unwrap();
    let poses = b.subscriber::<VisionPoseTopic>().unwrap();
    let other = Chain::ALL[1 - chain.camera_id() as usize];
    let blobs = b
        .subscriber_at::<VisionBlobsTopic>(chain.topic(VisionBlobsTopic::NAME))
        .unwrap();
    let others_blobs = b
        .subscriber_at::<VisionBlobsTopic>(other.topic(VisionBlobsTopic::NAME))
        .unwrap();

    // The camera 6 m in front of the target, looking at it.
    let (camera, target) = (Camera::default(), Target::default());
    let c = target.centre_m + Vector3::new(6.0, 0.0, 0.0);
    let pose = Pose::looking(c, std::f64::consts::PI, 0.0, 0.0);
    let f = render(&camera, &target, &pose, &RenderConfig::default());
    let t_frame = 5_000_000_000u64;
    let angle = PlatformState {
        angle_deg: 10.0,
        target_angle_deg: 10.0,
        ..Default::default()
    };
    // Readings before and after the exposure, then the frame.
    for t in [t_frame - 100_000_000, t_frame + 100_000_000] {
        platform.publish(t, &angle).unwrap();
        reference.platform(t, 10f64.to_radians());
    }
    let header = FrameHeader {
        msg: MsgHeader {
            t_event_ns: t_frame,
            ..Default::default()
        },
        width: f.width as u32,
        height: f.height as u32,
        pixel_format: PIXEL_FORMAT_MONO8,
        ..Default::default()
    };
    frames.publish(header, &f.pixels).unwrap();
    let img = Image::new(f.width, f.height, &f.pixels[..]).unwrap();
    let mut expected = reference.frame(t_frame, &img);
    expected.extend(reference.finish());
    let fix = expected
        .iter()
        .find_map(|o| o.fix.as_ref().ok())
        .expect("the core finds a pose");

    let mut got = None;
    step_until(&mut node, || {
        if let Some(m) = poses.receive().unwrap() {
            got = Some(m);
        }
        got.is_some()
    });
    let got = got.unwrap();
    assert_eq!(got.header.t_event_ns, t_frame);
    assert_eq!(
        (got.payload.x_m, got.payload.y_m, got.payload.yaw_rad),
        (fix.pose[0], fix.pose[1], fix.pose[2]),
        "the node publishes its core's pose, bit for bit"
    );
    assert_eq!(got.payload.leds_used as usize, fix.leds_used);
    assert_eq!(got.payload.camera_id, chain.camera_id());
    assert_eq!(node.vision_counters().poses, 1);
    // The blobs went out before the pose: on this chain's topic, not on the other's.
    assert!(blobs
        .receive()
        .unwrap()
        .is_some_and(|m| m.payload.count >= 6));
    assert!(others_blobs.receive().unwrap().is_none());
}

#[test]
fn the_gateway_node_serves_the_pose_and_releases_its_port_when_finished() {
    use agvloc_bus::payload::FusionPose;
    use agvloc_gateway::map::{decode_pose_block, WordOrder, POSE_BLOCK_LEN};
    use agvloc_gateway::GatewayConfig;
    use agvloc_runtime::nodes::gateway::GatewayNode;

    let domain = format!("rtgw{}", std::process::id());
    let b = bus(&domain, "gateway");
    let mut node = GatewayNode::new(
        &b,
        GatewayConfig {
            bind: "127.0.0.1:0".parse().unwrap(),
            ..GatewayConfig::default()
        },
    )
    .unwrap();
    let at = node.local_addr();
    let mut poses = b.publisher::<FusionPoseTopic>().unwrap();
    let pose = FusionPose {
        x_m: 12.345,
        y_m: -6.5,
        yaw_rad: 0.25,
        covariance: [1e-6, 0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 0.0, 1e-8],
        state: STATE_TRACKING,
        leds_used: 14,
        ..Default::default()
    };
    let read = || -> Option<agvloc_gateway::map::Decoded> {
        let mut s = std::net::TcpStream::connect(at).ok()?;
        s.set_read_timeout(Some(std::time::Duration::from_secs(2)))
            .ok()?;
        let regs = agvloc_gateway::client::read_holding(&mut s, 1, 1, 0, POSE_BLOCK_LEN)
            .ok()?
            .ok()?;
        let mut r = [0u16; POSE_BLOCK_LEN as usize];
        r.copy_from_slice(&regs);
        Some(decode_pose_block(&r, WordOrder::HighFirst))
    };
    let mut served = None;
    step_until(&mut node, || {
        poses.publish(MonotonicClock.now_ns(), &pose).unwrap();
        served = read().filter(|d| d.pose_valid);
        served.is_some()
    });
    let d = served.unwrap();
    assert_eq!((d.state_name, d.leds_used), ("tracking", 14));
    assert!(
        (d.x_mm - 12_345.0).abs() < 0.01 && (d.y_mm + 6_500.0).abs() < 0.01,
        "{d:?}"
    );
    node.finish(MonotonicClock.now_ns()).unwrap();
    drop(node);
    assert!(
        std::net::TcpStream::connect(at).is_err(),
        "the port is released"
    );
}

#[test]
fn the_camera_node_publishes_a_folder_s_frames_as_they_are() {
    use agvloc_bus::payload::PIXEL_FORMAT_MONO8;
    use agvloc_bus::topic::CameraFrameTopic;
    use agvloc_camera::node::NodeConfig;
    use agvloc_camera::{DeviceSpec, FileOptions};
    use agvloc_runtime::nodes::camera::{CameraBusNode, Opener};

    let dir = scratch::scratch_dir("rtcamera");
    let frames: Vec<Vec<u8>> = (0..3u8)
        .map(|k| {
            (0..64 * 48)
                .map(|i| (i as u8).wrapping_mul(k + 1))
                .collect()
        })
        .collect();
    for (k, px) in frames.iter().enumerate() {
        agvloc_camera::sequence::write_png(
            &dir.join(format!("f{k}.png")),
            64,
            48,
            PIXEL_FORMAT_MONO8,
            px,
        )
        .unwrap();
    }
    let domain = format!("rtcamera{}", std::process::id());
    let b = bus(&domain, "camera");
    let sub = b.slice_subscriber::<CameraFrameTopic>().unwrap();
    let spec = DeviceSpec::Sequence(dir.to_path_buf());
    let open: Opener = Box::new(move || {
        let files = FileOptions {
            rate_hz: Some(50.0),
            looped: false,
            as_fast_as_possible: true,
            frames_topic: None,
        };
        agvloc_camera::open(&spec, &files, Arc::new(MonotonicClock))
    });
    let mut node = CameraBusNode::new(
        NodeConfig::default(),
        open,
        Some(&b),
        1 << 20,
        None,
        Chain::Front,
    )
    .unwrap();
    let mut got = Vec::new();
    let clock = MonotonicClock;
    for _ in 0..1000 {
        let step = node.step(clock.now_ns()).unwrap();
        while let Some(s) = sub.receive().unwrap() {
            got.push((*s.header(), s.pixels().to_vec()));
        }
        if step == Step::Ended {
            break;
        }
    }
    node.finish(clock.now_ns()).unwrap();
    while let Some(s) = sub.receive().unwrap() {
        got.push((*s.header(), s.pixels().to_vec()));
    }
    assert_eq!(got.len(), 3);
    for ((h, px), want) in got.iter().zip(&frames) {
        assert_eq!(
            (h.width, h.height, h.pixel_format),
            (64, 48, PIXEL_FORMAT_MONO8)
        );
        assert_eq!(px, want, "the pixels as they are in the file");
    }
    assert!(got
        .windows(2)
        .all(|w| w[1].0.msg.t_event_ns > w[0].0.msg.t_event_ns));
    assert_eq!(node.camera().counters().published, 3);
}

/// Two targets 6.5 m right of a path along +x, 10 m apart (at x = 2 and 12 m), facing it; the
/// camera 2.83 m ahead of the control centre, its head mounted looking backwards (offset 180°).
fn two_boards() -> agvloc_runtime::nodes::serial::Aiming {
    let wall = |id: u16, x: f64| agvloc_fusion::handover::Placement {
        id,
        centre_m: nalgebra::Vector2::new(x, -6.5),
        normal_rad: std::f64::consts::FRAC_PI_2,
    };
    agvloc_runtime::nodes::serial::Aiming {
        targets: vec![wall(1, 2.0), wall(2, 12.0)],
        rotation_centre_body_m: nalgebra::Vector2::new(2.83, 0.0),
        yaw_offset_rad: std::f64::consts::PI,
        handover: agvloc_fusion::handover::HandoverConfig::default(),
        give_way_to: None,
    }
}

/// Steps a platform node until it has read the head `n` times, calling `before` with the host
/// time before every step.
fn readings(
    node: &mut agvloc_runtime::nodes::serial::PlatformNode,
    n: usize,
    mut before: impl FnMut(u64),
) {
    let mut taken = 0;
    for _ in 0..100_000 {
        if taken == n {
            break;
        }
        let now = MonotonicClock.now_ns();
        before(now);
        match node.step(now).unwrap() {
            Step::Wait(d) => std::thread::sleep(d.min(std::time::Duration::from_millis(10))),
            _ if node.latest().is_some() => taken += 1,
            _ => {}
        }
    }
    assert_eq!(taken, n, "the head was read");
}

/// The parts of a test's platform node: the directory of the head's pseudo-terminal link
/// (removed when dropped), the mock head, the bus, the node.
type TestPlatform = (
    scratch::Scratch,
    agvloc_mocks::serial_device::DeviceThread<agvloc_mocks::platform::SimHead>,
    Bus<ipc::Service>,
    agvloc_runtime::nodes::serial::PlatformNode,
);

/// A tracking platform node (the paper's camera, a 30°/s head) on a mock Pelco-D head on a
/// pseudo-terminal, on a bus of its own domain named after `tag`; with `aim`, it hands over.
fn tracking_platform(
    tag: &str,
    aim: Option<agvloc_runtime::nodes::serial::Aiming>,
) -> TestPlatform {
    tracking_platform_with(
        tag,
        aim,
        agvloc_platform::HeadSettings::default().limits_deg,
        Chain::Front,
    )
}

/// [`tracking_platform`] with the head's soft limits `limits_deg`, of camera chain `chain`.
fn tracking_platform_with(
    tag: &str,
    aim: Option<agvloc_runtime::nodes::serial::Aiming>,
    limits_deg: (f64, f64),
    chain: Chain,
) -> TestPlatform {
    use agvloc_bus::topic::RawPlatformTopic;
    use agvloc_mocks::platform::{HeadConfig, SimHead};
    use agvloc_mocks::serial_device::DeviceThread;
    use agvloc_runtime::nodes::serial::{PlatformNode, SerialSource, Tracking};

    let dir = scratch::scratch_dir(tag);
    let dev = DeviceThread::spawn(SimHead::new(HeadConfig::default()), dir.join("head")).unwrap();
    let b = bus(&format!("{tag}{}", std::process::id()), "platform");
    let opened = SerialSource::Port(dev.path().to_path_buf(), 9600)
        .open::<RawPlatformTopic>(Some(&b), Arc::new(MonotonicClock))
        .unwrap();
    let head = agvloc_platform::PelcoHead::new(
        opened.link,
        agvloc_platform::HeadSettings {
            limits_deg,
            ..agvloc_platform::HeadSettings::default()
        },
    );
    let tracking = Some(Tracking {
        fx_px: 3826.0,
        cx_px: 1280.0,
        pan_speed_dps: 30.0,
        aim,
    });
    let node = PlatformNode::new(&b, head, opened.clock, false, tracking, None, chain).unwrap();
    (dir, dev, b, node)
}

#[test]
fn a_tracking_platform_node_dropped_without_finishing_still_stops_the_head() {
    use agvloc_protocols::pelco_d::Command;

    let (_dir, dev, b, mut node) = tracking_platform("rtplatform", None);
    let mut readings = 0;
    step_until(&mut node, || {
        readings += 1;
        readings > 5
    });
    // No blobs, the AGV turning right: the servo holds the direction, turning the head left
    // (away from its lower limit at 0°, where it starts).
    let mut twist = b
        .publisher::<agvloc_bus::topic::OdometryTwistTopic>()
        .unwrap();
    twist
        .publish(
            MonotonicClock.now_ns(),
            &agvloc_bus::payload::OdometryTwist {
                omega_radps: -0.2,
                ..Default::default()
            },
        )
        .unwrap();
    let turning = |cmds: &[Command]| {
        cmds.iter()
            .any(|c| matches!(c, Command::PanLeft { .. } | Command::PanRight { .. }))
    };
    let mut n = 0;
    while !dev.with(|h| turning(&h.commands)).unwrap() {
        node.step(MonotonicClock.now_ns() + n * 200_000_000)
            .unwrap();
        n += 1;
        assert!(n < 200, "the servo never turned the head");
    }
    drop(node); // as a panic in a step would
    let last = dev.with(|h| h.commands.last().cloned()).unwrap();
    assert_eq!(last, Some(Command::Stop), "the head is left still");
}

#[test]
fn a_platform_node_with_hand_over_points_at_each_target_in_turn_from_the_fused_pose() {
    use agvloc_bus::payload::{FusionPose, STATE_LOST, STATE_TRACKING};
    use agvloc_bus::topic::FusionPoseTopic;
    use agvloc_mocks::platform::SimHead;
    use agvloc_protocols::pelco_d::Command;

    let aim = two_boards();
    let (_dir, dev, b, mut node) = tracking_platform("rtaim", Some(aim));
    let mut poses = b.publisher::<FusionPoseTopic>().unwrap();
    let pose = |x: f64, vx_mps: f64, state: u32| FusionPose {
        x_m: x,
        vx_mps,
        state,
        ..FusionPose::default()
    };
    let set_pan = |h: &mut SimHead| -> Vec<f64> {
        h.commands
            .iter()
            .filter_map(|c| match c {
                Command::SetPan { hundredths } => Some(f64::from(*hundredths) / 100.0),
                _ => None,
            })
            .collect()
    };
    // Standing with the camera straight across from target 1: it looks at 1, at −90° from the
    // AGV's axis, which the backwards head reads as 90°: absolute moves there (at most 80°
    // a step, never across 0°/360°).
    let mut sent = Vec::new();
    step_until(&mut node, || {
        poses
            .publish(MonotonicClock.now_ns(), &pose(-0.83, 0.0, STATE_TRACKING))
            .unwrap();
        sent = dev.with(set_pan).unwrap();
        sent.last().is_some_and(|d| (d - 90.0).abs() < 0.011)
    });
    assert!(sent.iter().all(|d| (0.0..=90.01).contains(d)), "{sent:?}");
    assert_eq!(node.aimed(), Some((Some(1), 0)));
    // Driving at 0.3 m/s, 1 m before target 1 leaves the view (3.3 s, less than the lead) with
    // target 2 in view for long: it hands over to 2, at atan2(−6.5, 4.5) − 180° = 124.7°
    // (led by the bearing's rate, under a degree) …
    let want = ((-6.5f64).atan2(4.5).to_degrees() - 180.0).rem_euclid(360.0);
    let moving = pose(4.67, 0.3, STATE_TRACKING);
    step_until(&mut node, || {
        poses.publish(MonotonicClock.now_ns(), &moving).unwrap();
        sent = dev.with(set_pan).unwrap();
        sent.last().is_some_and(|d| (d - want).abs() < 1.0)
    });
    assert_eq!(node.aimed(), Some((Some(2), 1)));
    // … and once there, follows it by turning at a speed, not by jumps (vision interpolates
    // the head's angle between its readings).
    step_until(&mut node, || {
        poses.publish(MonotonicClock.now_ns(), &moving).unwrap();
        dev.with(|h| {
            h.commands
                .iter()
                .rev()
                .take_while(|c| !matches!(c, Command::SetPan { .. }))
                .any(|c| matches!(c, Command::PanLeft { .. } | Command::PanRight { .. }))
        })
        .unwrap()
    });
    // A pose that is not valid, then one too old, is not aimed from: no further absolute move,
    // and no decision.
    let before = dev.with(set_pan).unwrap().len();
    for (age_ns, p) in [
        (0, pose(20.0, 0.3, STATE_LOST)),
        (2_000_000_000, pose(20.0, 0.3, STATE_TRACKING)),
    ] {
        // Five readings of the head (the node decides at each) with only this pose.
        readings(&mut node, 5, |now| {
            poses.publish(now.saturating_sub(age_ns), &p).unwrap();
        });
    }
    assert_eq!(dev.with(set_pan).unwrap().len(), before);
    assert_eq!(
        node.aimed(),
        Some((Some(2), 1)),
        "no decision without a pose"
    );
}

#[test]
fn a_target_the_head_cannot_point_at_within_its_limits_is_never_chosen() {
    use agvloc_bus::payload::{FusionPose, STATE_TRACKING};
    use agvloc_bus::topic::FusionPoseTopic;
    use agvloc_mocks::platform::SimHead;
    use agvloc_protocols::pelco_d::Command;

    // As the hand-over test: target 1 at 90° of the head, target 2 (where the rule would hand
    // over) at 124.7°; but the head stops at 110°.
    let aim = two_boards();
    let (_dir, dev, b, mut node) =
        tracking_platform_with("rtlimits", Some(aim), (0.0, 110.0), Chain::Front);
    let mut poses = b.publisher::<FusionPoseTopic>().unwrap();
    let moving = FusionPose {
        x_m: 4.67,
        vx_mps: 0.3,
        state: STATE_TRACKING,
        ..FusionPose::default()
    };
    // Five readings with the pose where target 1 has 3.3 s left and 2 would be taken: 1 is
    // kept (2 is beyond the limit), and no move beyond 110° is sent.
    readings(&mut node, 5, |now| {
        poses.publish(now, &moving).unwrap();
    });
    assert_eq!(node.aimed(), Some((Some(1), 0)));
    let beyond = dev
        .with(|h: &mut SimHead| {
            h.commands.iter().any(|c| {
                matches!(c, Command::SetPan { hundredths } if f64::from(*hundredths) / 100.0 > 110.0)
            })
        })
        .unwrap();
    assert!(!beyond, "a move beyond the soft limit");
}

/// A valid fused pose on the two boards' path: at `x_m`, driving at `vx_mps`.
fn fused(x_m: f64, vx_mps: f64) -> agvloc_bus::payload::FusionPose {
    agvloc_bus::payload::FusionPose {
        x_m,
        vx_mps,
        state: STATE_TRACKING,
        ..agvloc_bus::payload::FusionPose::default()
    }
}

/// Steps a hand-over platform standing across from target 1 until it aims at it.
fn aim_at_first(
    node: &mut agvloc_runtime::nodes::serial::PlatformNode,
    poses: &mut agvloc_bus::Publisher<ipc::Service, FusionPoseTopic>,
) {
    for _ in 0..100 {
        if node.aimed() == Some((Some(1), 0)) {
            break;
        }
        readings(node, 1, |now| {
            poses.publish(now, &fused(-0.83, 0.0)).unwrap();
        });
    }
    assert_eq!(node.aimed(), Some((Some(1), 0)));
}

#[test]
fn the_back_platform_keeps_its_target_while_the_front_camera_is_blind() {
    use agvloc_bus::payload::PlatformState;
    use agvloc_bus::topic::{FusionPoseTopic, PlatformStateTopic, Topic};

    // The back chain's platform (the two-board geometry of the hand-over test), giving way to
    // the front camera.
    let aim = agvloc_runtime::nodes::serial::Aiming {
        give_way_to: Some(Chain::Front),
        ..two_boards()
    };
    let (_dir, _dev, b, mut node) = tracking_platform_with(
        "rtgiveway",
        Some(aim),
        agvloc_platform::HeadSettings::default().limits_deg,
        Chain::Back,
    );
    assert_eq!(node.name(), "back-platform");
    let mut poses = b.publisher::<FusionPoseTopic>().unwrap();
    let mut vision = b.publisher::<VisionPoseTopic>().unwrap();
    let mut front_head = b.publisher::<PlatformStateTopic>().unwrap();
    assert_eq!(
        PlatformStateTopic::NAME,
        Chain::Front.topic("platform/state")
    );
    let seen_by = |chain: Chain| VisionPose {
        camera_id: chain.camera_id(),
        ..VisionPose::default()
    };
    let head = |angle_deg: f64, target_angle_deg: f64| PlatformState {
        angle_deg,
        target_angle_deg,
        ..PlatformState::default()
    };
    // With no target yet it takes one, whatever the front camera does.
    aim_at_first(&mut node, &mut poses);
    // Where target 1 has 3.3 s left (more than the 1 s of giving way) and the rule alone would
    // hand over to 2 (the hand-over test): this camera sees (its own poses), the front one has
    // given no pose: it keeps 1, decision after decision.
    readings(&mut node, 8, |now| {
        poses.publish(now, &fused(4.67, 0.3)).unwrap();
        vision.publish(now, &seen_by(Chain::Back)).unwrap();
    });
    assert_eq!(node.aimed(), Some((Some(1), 0)));
    let waited = node.gave_way();
    assert!(waited >= 2, "{waited}");
    // The front camera sees, but its head is turning (30° from where it was sent): still blind.
    readings(&mut node, 8, |now| {
        poses.publish(now, &fused(4.67, 0.3)).unwrap();
        vision.publish(now, &seen_by(Chain::Back)).unwrap();
        vision.publish(now, &seen_by(Chain::Front)).unwrap();
        front_head.publish(now, &head(100.0, 130.0)).unwrap();
    });
    assert_eq!(node.aimed(), Some((Some(1), 0)));
    assert!(node.gave_way() > waited);
    // Its head there, the front camera sees: the hand-over is made.
    for _ in 0..100 {
        if node.aimed() == Some((Some(2), 1)) {
            break;
        }
        readings(&mut node, 1, |now| {
            poses.publish(now, &fused(4.67, 0.3)).unwrap();
            vision.publish(now, &seen_by(Chain::Back)).unwrap();
            vision.publish(now, &seen_by(Chain::Front)).unwrap();
            front_head.publish(now, &head(130.0, 130.0)).unwrap();
        });
    }
    assert_eq!(node.aimed(), Some((Some(2), 1)));
}

#[test]
fn the_back_platform_turns_when_its_own_target_runs_out_or_it_is_blind_itself() {
    use agvloc_bus::topic::FusionPoseTopic;

    for (x_m, own_sees) in [(5.5, true), (4.67, false)] {
        let aim = agvloc_runtime::nodes::serial::Aiming {
            give_way_to: Some(Chain::Front),
            ..two_boards()
        };
        let tag = format!("rtgiveup{}", u8::from(own_sees));
        let (_dir, _dev, b, mut node) = tracking_platform_with(
            &tag,
            Some(aim),
            agvloc_platform::HeadSettings::default().limits_deg,
            Chain::Back,
        );
        let mut poses = b.publisher::<FusionPoseTopic>().unwrap();
        let mut vision = b.publisher::<VisionPoseTopic>().unwrap();
        aim_at_first(&mut node, &mut poses);
        // The front camera blind all along (no pose of it). Target 1 with 0.5 s left: less
        // than the 1 s of giving way, it turns. Or this camera blind itself (no pose of its
        // own): waiting would gain nothing, it turns.
        for _ in 0..100 {
            if node.aimed() == Some((Some(2), 1)) {
                break;
            }
            readings(&mut node, 1, |now| {
                poses.publish(now, &fused(x_m, 0.3)).unwrap();
                if own_sees {
                    let p = VisionPose {
                        camera_id: 1,
                        ..VisionPose::default()
                    };
                    vision.publish(now, &p).unwrap();
                }
            });
        }
        assert_eq!(
            node.aimed(),
            Some((Some(2), 1)),
            "x {x_m} m, own sees {own_sees}"
        );
        assert_eq!(node.gave_way(), 0);
    }
}

/// `run --replay`'s replay plays nothing before the nodes that take its topics have started
/// (they start beside it) and said so on `health`: the fusion's first odometry is the
/// recording's first, however late it came up. Another subscriber, or the supervisor's report
/// of a fusion that failed, does not count. Without the report it plays after
/// `CONSUMER_WAIT` of its clock (passed in: no real waiting here).
#[test]
fn a_replay_waits_for_its_consumers_before_its_first_message() {
    use agvloc_bus::wire::Wire;
    use agvloc_record::{bus_channel, Recorder, RecorderOptions};
    use agvloc_runtime::nodes::replay::{ReplayNode, CONSUMER_WAIT};
    use agvloc_runtime::supervisor::ERROR_RESTARTING;

    let dir = scratch::scratch_dir("rtreplay-wait");
    let file = dir.join("odometry.mcap");
    let mut rec = Recorder::create(&file, RecorderOptions::default()).unwrap();
    let ch = rec
        .add_channel(&bus_channel("odometry/twist").unwrap())
        .unwrap();
    for k in 0..5u64 {
        let t = 1_000_000_000 + k * 10_000_000;
        let h = agvloc_bus::payload::MsgHeader {
            seq: k,
            t_event_ns: t,
            t_publish_ns: t,
        };
        let mut bytes = h.to_wire();
        bytes.extend(
            OdometryTwist {
                vx_mps: 0.1 * k as f64,
                ..Default::default()
            }
            .to_wire(),
        );
        rec.write(ch, t, t, bytes).unwrap();
    }
    rec.finish().unwrap();

    for reported in [true, false] {
        let b = bus(
            &format!("rtreplaywait{reported}{}", std::process::id()),
            "replay",
        );
        let mut node = ReplayNode::new(&b, &file, 0.0, 1 << 20)
            .unwrap()
            .for_consumers(&b, &["fusion"])
            .unwrap();
        // A subscriber that is not the fusion (a live view, say), and the supervisor saying
        // the fusion failed and restarts: nothing is played, however often it is stepped.
        let twist = b.subscriber::<OdometryTwistTopic>().unwrap();
        let mut health = b.publisher::<HealthTopic>().unwrap();
        let restarting = Health {
            last_error_code: ERROR_RESTARTING,
            ..Health::named("fusion")
        };
        health.publish(0, &restarting).unwrap();
        for _ in 0..3 {
            assert!(matches!(node.step(0).unwrap(), Step::Wait(_)));
        }
        assert_eq!(node.counters().messages_out, 0);
        if reported {
            // The fusion's own first report: it plays, every message from the first.
            let own = Health {
                status: HEALTH_OK,
                ..Health::named("fusion")
            };
            health.publish(1, &own).unwrap();
            let mut steps = 0;
            while node.step(1).unwrap() != Step::Ended {
                steps += 1;
                assert!(steps < 100, "the replay did not end");
            }
            let mut seqs = Vec::new();
            while let Some(m) = twist.receive().unwrap() {
                seqs.push(m.header.seq);
            }
            assert_eq!(seqs, [0, 1, 2, 3, 4]);
        } else {
            // Just short of the wait: still nothing; at it, everything.
            let wait = CONSUMER_WAIT.as_nanos() as u64;
            assert!(matches!(node.step(wait - 1).unwrap(), Step::Wait(_)));
            assert_eq!(node.counters().messages_out, 0);
            let mut steps = 0;
            while node.step(wait).unwrap() != Step::Ended {
                steps += 1;
                assert!(steps < 100, "the replay did not end");
            }
            assert_eq!(node.counters().messages_out, 5);
        }
    }
}

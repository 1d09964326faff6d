//! The topics of SPEC §2: each names its service, its payload type and its quality of service
//! once, so that no node spells them twice.

use crate::payload::*;
use crate::wire::Wire;
use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;
use std::fmt::Debug;

/// Quality of service of one topic, stated explicitly (never iceoryx2's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Qos {
    /// Messages a late subscriber receives on joining.
    pub history: usize,
    /// Messages a subscriber may hold unread.
    pub buffer: usize,
    /// When a subscriber's buffer is full: `true` drops its oldest message (the sequence
    /// number shows the gap), `false` makes the publisher fail the send.
    pub safe_overflow: bool,
    /// Publishers the service admits.
    pub max_publishers: usize,
    /// Subscribers the service admits.
    pub max_subscribers: usize,
}

/// A fixed-size topic.
pub trait Topic: 'static {
    /// The service name on the bus.
    const NAME: &'static str;
    /// Its quality of service.
    const QOS: Qos;
    /// The payload type.
    type Payload: Wire + ZeroCopySend + Copy + Default + Debug + Serialize + 'static;
}

const fn qos(history: usize, buffer: usize) -> Qos {
    Qos {
        history,
        buffer,
        safe_overflow: true,
        max_publishers: 4,
        max_subscribers: 16,
    }
}

macro_rules! topics {
    ($( $(#[$m:meta])* $marker:ident = $name:literal : $payload:ty, $qos:expr; )*) => {
        $(
            $(#[$m])*
            #[derive(Debug, Clone, Copy)]
            pub struct $marker;
            impl Topic for $marker {
                const NAME: &'static str = $name;
                const QOS: Qos = $qos;
                type Payload = $payload;
            }
        )*
        /// Names of the fixed-size topics, in SPEC order (without `camera/frame`).
        pub const FIXED_TOPICS: &[&str] = &[$($name),*];
    };
}

topics! {
    /// `platform/state`, 10 Hz.
    PlatformStateTopic = "platform/state": PlatformState, qos(1, 32);
    /// `imu/sample`, 60 Hz: a second of samples may wait unread.
    ImuSampleTopic = "imu/sample": ImuSample, qos(1, 64);
    /// `plc/wheels`, 10 Hz.
    PlcWheelsTopic = "plc/wheels": PlcWheels, qos(1, 32);
    /// `odometry/twist`, 10 Hz.
    OdometryTwistTopic = "odometry/twist": OdometryTwist, qos(1, 32);
    /// `vision/blobs`, camera rate.
    VisionBlobsTopic = "vision/blobs": VisionBlobs, qos(1, 16);
    /// `vision/pose`, camera rate.
    VisionPoseTopic = "vision/pose": VisionPose, qos(1, 32);
    /// `fusion/pose`, ≥ 10 Hz (up to the IMU rate).
    FusionPoseTopic = "fusion/pose": FusionPose, qos(1, 128);
    /// `health`, 1 Hz per node: a late subscriber sees the last reports of several nodes.
    HealthTopic = "health": Health, qos(16, 64);
}

/// `camera/frame`: a [`FrameHeader`] and the pixels as a zero-copy `[u8]` slice.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrameTopic;

impl CameraFrameTopic {
    /// The service name on the bus.
    pub const NAME: &'static str = "camera/frame";
    /// Frames are large and only the newest matters: no history, two frames may wait, the
    /// oldest is dropped when a consumer falls behind (the sequence number shows it).
    pub const QOS: Qos = Qos {
        history: 0,
        buffer: 2,
        safe_overflow: true,
        max_publishers: 1,
        max_subscribers: 4,
    };
    /// Pixel bytes of a 2560×2048 Mono8 frame: the default capacity.
    pub const DEFAULT_MAX_BYTES: usize = 2560 * 2048;
}

/// Every topic name, `camera/frame` first.
pub fn all_topics() -> impl Iterator<Item = &'static str> {
    std::iter::once(CameraFrameTopic::NAME).chain(FIXED_TOPICS.iter().copied())
}

//! The topics of docs/design.md §2: each names its service, its payload type and its quality of service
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
        /// Names of the fixed-size topics, in the order of docs/design.md §2 (without `camera/frame`).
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
    HealthTopic = "health": Health, Qos {
        // Every node reports, and the supervisor reports for each node that is down.
        max_publishers: 32,
        ..qos(16, 64)
    };
    /// `gateway/command`: what the PLC asked for through the command block; rare.
    GatewayCommandTopic = "gateway/command": GatewayCommand, qos(0, 16);
}

/// A topic whose messages are a header and a `[u8]` slice (frames, raw device traffic).
pub trait SliceTopic: 'static {
    /// The service name on the bus.
    const NAME: &'static str;
    /// Its quality of service.
    const QOS: Qos;
    /// Capacity in bytes a publisher reserves when none is given.
    const DEFAULT_MAX_BYTES: usize;
    /// The user header.
    type Header: Wire + ZeroCopySend + Copy + Default + Debug + Serialize + 'static;
    /// The header's sequence number and times.
    fn msg(header: &Self::Header) -> &MsgHeader;
    /// The same, mutable.
    fn msg_mut(header: &mut Self::Header) -> &mut MsgHeader;
    /// Checks that `len` slice bytes fit `header`; the error says why not.
    fn check(header: &Self::Header, len: usize) -> Result<(), String>;
}

/// `camera/frame`: a [`FrameHeader`] and the pixels as a zero-copy `[u8]` slice.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrameTopic;

impl SliceTopic for CameraFrameTopic {
    const NAME: &'static str = "camera/frame";
    /// Frames are large and only the newest matters: no history, two frames may wait, the
    /// oldest is dropped when a consumer falls behind (the sequence number shows it).
    const QOS: Qos = Qos {
        history: 0,
        buffer: 2,
        safe_overflow: true,
        max_publishers: 1,
        max_subscribers: 4,
    };
    /// A 2560×2048 Mono8 frame.
    const DEFAULT_MAX_BYTES: usize = 2560 * 2048;
    type Header = FrameHeader;
    fn msg(h: &FrameHeader) -> &MsgHeader {
        &h.msg
    }
    fn msg_mut(h: &mut FrameHeader) -> &mut MsgHeader {
        &mut h.msg
    }
    fn check(h: &FrameHeader, len: usize) -> Result<(), String> {
        match h.frame_bytes() {
            Some(n) if n == len => Ok(()),
            Some(n) => Err(format!(
                "header says {}x{} ({n} bytes) but {len} pixel bytes were given",
                h.width, h.height
            )),
            None => Err(format!("unsupported pixel format 0x{:08x}", h.pixel_format)),
        }
    }
}

macro_rules! raw_topics {
    ($( $(#[$m:meta])* $marker:ident = $name:literal; )*) => {
        $(
            $(#[$m])*
            #[derive(Debug, Clone, Copy)]
            pub struct $marker;
            impl SliceTopic for $marker {
                const NAME: &'static str = $name;
                /// Every chunk matters for a faithful recording: a deep buffer, no history.
                const QOS: Qos = Qos {
                    history: 0,
                    buffer: 1024,
                    safe_overflow: true,
                    max_publishers: 2,
                    max_subscribers: 4,
                };
                /// A UDP datagram at most.
                const DEFAULT_MAX_BYTES: usize = 65_536;
                type Header = RawHeader;
                fn msg(h: &RawHeader) -> &MsgHeader {
                    &h.msg
                }
                fn msg_mut(h: &mut RawHeader) -> &mut MsgHeader {
                    &mut h.msg
                }
                fn check(h: &RawHeader, _len: usize) -> Result<(), String> {
                    match h.direction {
                        DIRECTION_RX | DIRECTION_TX => Ok(()),
                        d => Err(format!("direction {d} is neither rx (0) nor tx (1)")),
                    }
                }
            }
        )*
        /// Names of the raw device-traffic topics.
        pub const RAW_TOPICS: &[&str] = &[$($name),*];
    };
}

raw_topics! {
    /// `raw/platform`: Pelco-D bytes to and from the rotating platform.
    RawPlatformTopic = "raw/platform";
    /// `raw/imu`: XBus bytes to and from the IMU.
    RawImuTopic = "raw/imu";
    /// `raw/plc`: odometry telegrams from the PLC, as received.
    RawPlcTopic = "raw/plc";
}

/// `log`: the lines the nodes log (level info and above), a [`LogHeader`] and the text as a
/// UTF-8 `[u8]` slice (docs/design.md §2).
#[derive(Debug, Clone, Copy)]
pub struct LogTopic;

impl SliceTopic for LogTopic {
    const NAME: &'static str = "log";
    /// Lines come in bursts (a device that fails logs at every retry): a deep buffer; a late
    /// reader (the black box starting, a view) gets the last 64 lines; one publisher per
    /// process (`agvloc run` and each `--node` process).
    const QOS: Qos = Qos {
        history: 64,
        buffer: 256,
        safe_overflow: true,
        max_publishers: 16,
        max_subscribers: 16,
    };
    const DEFAULT_MAX_BYTES: usize = LOG_TEXT_BYTES;
    type Header = LogHeader;
    fn msg(h: &LogHeader) -> &MsgHeader {
        &h.msg
    }
    fn msg_mut(h: &mut LogHeader) -> &mut MsgHeader {
        &mut h.msg
    }
    fn check(h: &LogHeader, len: usize) -> Result<(), String> {
        if log_level_name(h.level).is_none() {
            return Err(format!(
                "level {} is none of debug (1), info (2), warn (3), error (4)",
                h.level
            ));
        }
        if len > LOG_TEXT_BYTES {
            return Err(format!(
                "{len} bytes of text exceed a line's {LOG_TEXT_BYTES}"
            ));
        }
        Ok(())
    }
}

/// Whether `topic`'s messages come from a publisher per node (`health`) or per process
/// (`log`) by design: each publisher has its own sequence, so a gap between two messages is
/// no loss.
pub fn sequence_per_publisher(topic: &str) -> bool {
    topic == HealthTopic::NAME || topic == LogTopic::NAME
}

/// Every topic name: `camera/frame`, the fixed-size topics, `log`, the raw ones, then the back
/// camera chain's own ([`Chain::Back`]).
pub fn all_topics() -> impl Iterator<Item = &'static str> {
    std::iter::once(CameraFrameTopic::NAME)
        .chain(FIXED_TOPICS.iter().copied())
        .chain(std::iter::once(LogTopic::NAME))
        .chain(RAW_TOPICS.iter().copied())
        .chain(BACK_TOPICS.iter().copied())
}

/// The topics each camera chain (camera, platform, vision) has its own of: the front chain's
/// under their plain names, the back chain's under `back/` ([`BACK_TOPICS`], in the same
/// order). `vision/pose` is shared: its `camera_id` says whose it is.
pub const CHAIN_TOPICS: &[&str] = &[
    CameraFrameTopic::NAME,
    PlatformStateTopic::NAME,
    VisionBlobsTopic::NAME,
    RawPlatformTopic::NAME,
];

/// The back chain's names of [`CHAIN_TOPICS`]: the same payloads, schemas and quality of
/// service under `back/`.
pub const BACK_TOPICS: &[&str] = &[
    "back/camera/frame",
    "back/platform/state",
    "back/vision/blobs",
    "back/raw/platform",
];

/// One camera chain: a camera on its rotating platform and the vision of its frames
/// (docs/design.md §2). The front chain is camera 0, the back chain camera 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Chain {
    /// Camera 0: the plain topic and node names.
    #[default]
    Front,
    /// Camera 1: its topics under `back/`, its nodes `back-camera`, `back-platform`,
    /// `back-vision`.
    Back,
}

impl Chain {
    /// Both chains, front first.
    pub const ALL: [Chain; 2] = [Chain::Front, Chain::Back];

    /// Its `camera_id` on `vision/pose`.
    pub fn camera_id(self) -> u32 {
        match self {
            Chain::Front => 0,
            Chain::Back => 1,
        }
    }

    /// The chain of `camera_id`, if there is one.
    pub fn of_camera(camera_id: u32) -> Option<Chain> {
        Chain::ALL.into_iter().find(|c| c.camera_id() == camera_id)
    }

    /// This chain's name of `topic`: its own for a topic of [`CHAIN_TOPICS`], the shared one
    /// for every other.
    pub fn topic(self, topic: &'static str) -> &'static str {
        match (self, CHAIN_TOPICS.iter().position(|t| *t == topic)) {
            (Chain::Back, Some(k)) => BACK_TOPICS[k],
            _ => topic,
        }
    }

    /// This chain's name of node `node` (`camera`, `platform`, `vision`): `back-…` for the back
    /// chain.
    pub fn node(self, node: &'static str) -> &'static str {
        match (self, node) {
            (Chain::Back, "camera") => "back-camera",
            (Chain::Back, "platform") => "back-platform",
            (Chain::Back, "vision") => "back-vision",
            _ => node,
        }
    }
}

/// The topic whose payload, schema and quality of service `name` has: itself, or for a back
/// chain topic the front chain's (`back/platform/state` → `platform/state`).
pub fn base_topic(name: &str) -> &str {
    match BACK_TOPICS.iter().position(|t| *t == name) {
        Some(k) => CHAIN_TOPICS[k],
        None => name,
    }
}

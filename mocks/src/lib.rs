//! Simulated devices for agvloc's tests and for people testing without hardware: each speaks
//! its real wire protocol (Pelco-D, XBus, the PLC telegram) over a pseudo-terminal or a
//! loopback socket, so that the real drivers run against them unchanged, and each can inject
//! the faults a real link suffers.
// Only the mock GigE Vision camera (feature `aravis`) has unsafe code: libaravis's fill callback.
#![deny(unsafe_code)]

pub mod calibration;
pub mod faults;
#[cfg(feature = "aravis")]
pub mod gv_camera;
pub mod hall;
pub mod imu;
pub mod limit;
pub mod platform;
pub mod plc;
pub mod pty;
pub mod render;
pub mod sensors;
pub mod serial_device;
pub mod sim;
pub mod world;

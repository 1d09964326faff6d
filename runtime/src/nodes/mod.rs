//! The nodes. Each is created from its settings on a bus, stepped with the host time passed
//! in, and finished ([`crate::Node`]).

pub mod blackbox;
pub mod camera;
pub mod fusion;
pub mod gateway;
pub mod plc;
pub mod replay;
pub mod serial;
pub mod vision;

//! agvloc's mathematics (docs/design.md §3): plain functions and structs that take data and return data,
//! knowing nothing of devices, threads, time or the bus.
#![forbid(unsafe_code)]

pub mod blobs;
pub mod calibration;
pub mod camera;
pub mod distinguish;
pub mod estimator;
pub mod files;
pub mod handover;
pub mod kinematics;
pub mod motion;
pub mod mounting;
pub mod node;
pub mod paper;
pub mod pnp;
pub mod relation;
pub mod sr_cdkf;
pub mod target;
pub mod twist_log;
pub mod vision;
pub mod vision_node;
pub mod vlpo;

/// The tests' scratch directories (shared with the workspace's integration tests).
#[cfg(test)]
mod gauss;
#[cfg(test)]
#[path = "../../tests/common/scratch.rs"]
mod scratch;

//! agvloc's mathematics (SPEC §3): plain functions and structs that take data and return data,
//! knowing nothing of devices, threads, time or the bus.
#![forbid(unsafe_code)]

pub mod estimator;
pub mod kinematics;
pub mod motion;
pub mod mounting;
pub mod node;
pub mod paper;
pub mod sr_cdkf;
pub mod twist_log;
pub mod vlpo;

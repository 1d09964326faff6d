//! Byte-level codecs of every wire protocol agvloc speaks (`docs/protocols.md`): the Pelco-D
//! rotating platform, the Xsens XBus IMU and agvloc's own PLC odometry telegram.
//!
//! Pure functions and small state machines: no I/O, no allocation on the decoding paths, no
//! panics on any input (fuzzed: `fuzz/`). Streaming decoders take bytes as they come,
//! resynchronise after garbage and false preambles, and count every error they skip.
#![forbid(unsafe_code)]

pub mod pelco_d;
pub mod plc_telegram;
pub mod xbus;

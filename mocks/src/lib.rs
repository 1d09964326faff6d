//! Simulated devices for agvloc's tests and for people testing without hardware: each speaks
//! its real wire protocol (Pelco-D, XBus, the PLC telegram) over a pseudo-terminal or a
//! loopback socket, so that the real drivers run against them unchanged, and each can inject
//! the faults a real link suffers.
// Only the mock GigE Vision camera (feature `aravis`) has unsafe code: libaravis's fill callback.
#![deny(unsafe_code)]

/// Names for the variants of a fieldless enum (a scenario, a method): `ALL` (name, variant),
/// `name()`, `FromStr` whose error lists the names, and `Display`.
macro_rules! named_variants {
    ($ty:ident, $what:literal, [$(($name:literal, $variant:ident)),+ $(,)?]) => {
        impl $ty {
            /// All of them, by name.
            pub const ALL: [(&'static str, $ty); [$($name),+].len()] = [$(($name, $ty::$variant)),+];

            /// Its name.
            pub fn name(self) -> &'static str {
                Self::ALL
                    .iter()
                    .find(|(_, v)| *v == self)
                    .map_or("?", |(n, _)| n)
            }
        }

        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                Self::ALL
                    .iter()
                    .find(|(n, _)| *n == s)
                    .map(|(_, v)| *v)
                    .ok_or_else(|| {
                        let names: Vec<_> = Self::ALL.iter().map(|(n, _)| *n).collect();
                        format!(concat!("unknown ", $what, " `{}` (one of: {})"), s, names.join(", "))
                    })
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

pub mod calibration;
pub mod faults;
#[cfg(feature = "aravis")]
pub mod gv_camera;
pub mod hall;
pub mod imu;
pub mod limit;
pub mod longpath;
pub mod platform;
pub mod plc;
pub mod pty;
pub mod render;
pub mod sensors;
pub mod serial_device;
pub mod sim;
pub mod world;

/// The tests' scratch directories (shared with the workspace's integration tests).
#[cfg(test)]
#[path = "../../tests/common/scratch.rs"]
mod scratch;

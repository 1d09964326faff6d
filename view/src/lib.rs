//! agvloc in [Foxglove](https://foxglove.dev): the bus turned into Foxglove's well-known
//! schemas — poses with covariance ellipses, the AGV's outline and trajectory, the LED target,
//! the camera's field of view on the rotating platform, the frames world → agv → platform →
//! camera, a small annotated camera image, health as `Log`, and numeric channels for plots.
//!
//! - [`scene::Scene`] converts; it is fed bus messages in publish-time order.
//! - [`live::LiveView`] feeds it from the bus and serves it over the Foxglove WebSocket
//!   protocol (`agvloc view`); a slow client loses its oldest messages, the pipeline never
//!   waits for it (the view's subscribers overflow, the server's queues drop).
//! - [`export::export`] feeds it from a recording and writes an MCAP file Foxglove opens
//!   (`agvloc export --foxglove`); the native recording is left as it is.
//!
//! docs/live-view.md lists the channels, their schemas and units.

pub mod export;
pub mod geometry;
pub mod image;
pub mod live;
pub mod scene;

/// The Foxglove SDK the view is built on (its `Context` and sinks, for callers that add one).
pub use foxglove;
pub use scene::{ChainView, Scene, SceneConfig, SceneStats};

/// Why the view or an export could not go on.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// The bus refused.
    #[error(transparent)]
    Bus(#[from] agvloc_bus::BusError),
    /// The recording could not be read.
    #[error(transparent)]
    Record(#[from] agvloc_record::RecordError),
    /// Foxglove's server or writer refused.
    #[error("{what}: {reason}")]
    Foxglove {
        /// What was being done.
        what: String,
        /// The SDK's error.
        reason: String,
    },
    /// A file could not be written or renamed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A setting is out of range.
    #[error("{0}")]
    Config(String),
}

impl ViewError {
    pub(crate) fn foxglove(what: impl Into<String>, e: impl std::fmt::Display) -> Self {
        Self::Foxglove {
            what: what.into(),
            reason: e.to_string(),
        }
    }
}

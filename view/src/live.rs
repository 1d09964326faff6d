//! `agvloc view`: the bus, live, over the Foxglove WebSocket protocol.
//!
//! One [`LiveView`] holds the server and one subscriber per drawn topic. [`LiveView::poll`]
//! takes whatever the subscribers hold and converts it; the caller loops (the clock passed in).
//! The subscribers keep the topics' quality of service: a view that falls behind loses its
//! oldest messages (counted in `/rates`), it never holds a publisher up; the server keeps a
//! bounded queue per client and drops a slow client's oldest messages.

use crate::scene::{Scene, SceneConfig, SceneStats};
use crate::ViewError;
use agvloc_bus::dynamic::{self, AnySubscriber};
use agvloc_bus::{ipc, Bus, FrameSubscriber};
use foxglove::{Context, WebSocketServer, WebSocketServerHandle};

/// Where and as whom the server listens.
#[derive(Debug, Clone)]
pub struct ServerOptions {
    /// Address to bind (loopback unless the integrator chooses otherwise).
    pub host: String,
    /// Port (0: any free one; [`LiveView::port`] says which).
    pub port: u16,
    /// The name clients show.
    pub name: String,
    /// Messages queued per client before its oldest are dropped.
    pub backlog: usize,
}

impl Default for ServerOptions {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8765,
            name: "agvloc".into(),
            backlog: 256,
        }
    }
}

/// The topics the view draws or counts.
pub const TOPICS: &[&str] = &[
    "fusion/pose",
    "vision/pose",
    "platform/state",
    "health",
    "imu/sample",
    "odometry/twist",
    "plc/wheels",
    "vision/blobs",
];

/// The live view.
pub struct LiveView {
    server: WebSocketServerHandle,
    scene: Scene,
    subscribers: Vec<Box<dyn AnySubscriber>>,
    frames: Option<FrameSubscriber<ipc::Service>>,
}

impl LiveView {
    /// Subscribes to the bus and starts the server. `unix_offset_ns` is added to every bus
    /// time (the Unix time of the monotonic clock's zero), so that Foxglove shows wall-clock
    /// times.
    pub fn start(
        bus: &Bus<ipc::Service>,
        config: SceneConfig,
        options: &ServerOptions,
        unix_offset_ns: u64,
    ) -> Result<Self, ViewError> {
        config.check().map_err(ViewError::Config)?;
        let ctx = Context::new();
        let scene = Scene::new(&ctx, config.clone(), unix_offset_ns)?;
        let mut subscribers = Vec::new();
        for t in TOPICS {
            subscribers.push(dynamic::subscriber(bus, t)?);
        }
        let frames = if config.image_hz > 0.0 {
            Some(bus.frame_subscriber()?)
        } else {
            None
        };
        let server = WebSocketServer::new()
            .name(options.name.clone())
            .bind(options.host.clone(), options.port)
            .message_backlog_size(options.backlog.max(16))
            .context(&ctx)
            .start_blocking()
            .map_err(|e| {
                ViewError::foxglove(
                    format!("cannot serve on {}:{}", options.host, options.port),
                    e,
                )
            })?;
        Ok(Self {
            server,
            scene,
            subscribers,
            frames,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.port()
    }

    /// Clients connected now.
    pub fn clients(&self) -> usize {
        self.server.client_count()
    }

    /// Converts everything the subscribers hold; `now_ns` (host monotonic) paces the 1 Hz
    /// scene. Returns the messages taken.
    pub fn poll(&mut self, now_ns: u64) -> Result<usize, ViewError> {
        let mut n = 0;
        for s in &mut self.subscribers {
            while let Some(m) = s.receive()? {
                self.scene.wire(m.topic, &m.bytes, m.header.t_publish_ns);
                n += 1;
            }
        }
        if let Some(frames) = &self.frames {
            // Only the newest frame can be shown; the others are counted.
            while let Some(f) = frames.receive()? {
                let h = *f.header();
                self.scene.frame(&h, f.bytes(), h.msg.t_publish_ns);
                n += 1;
            }
        }
        self.scene.tick(now_ns);
        Ok(n)
    }

    /// What was sent and lost.
    pub fn stats(&self) -> SceneStats {
        self.scene.stats()
    }

    /// Stops the server and waits for it.
    pub fn stop(self) {
        self.server.stop().wait_blocking();
    }
}

/// The Unix time of the host's monotonic zero, ns (what [`LiveView::start`] wants).
pub fn unix_offset_ns(monotonic_now_ns: u64) -> u64 {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0);
    unix.saturating_sub(monotonic_now_ns)
}

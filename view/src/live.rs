//! `agvloc view`: the bus, live, over the Foxglove WebSocket protocol.
//!
//! One [`LiveView`] holds the server and one subscriber per drawn topic. [`LiveView::poll`]
//! takes whatever the subscribers hold and converts it; the caller loops (the clock passed in).
//! The subscribers keep the topics' quality of service: on the live system's topics (which
//! overflow) a view that falls behind loses its oldest messages (counted in `/rates`) and never
//! holds a publisher up; a lossless publisher (`agvloc replay`) waits for it as for any
//! subscriber. The server keeps a bounded queue per client and drops a slow client's oldest
//! messages.

use crate::scene::{Scene, SceneConfig, SceneStats};
use crate::ViewError;
use agvloc_bus::dynamic::{self, AnySubscriber};
use agvloc_bus::topic::{CameraFrameTopic, Chain, SliceTopic};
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
    "back/platform/state",
    "health",
    "imu/sample",
    "odometry/twist",
    "plc/wheels",
    "vision/blobs",
    "back/vision/blobs",
    "gateway/command",
    "log",
];

/// Messages of one topic converted per [`LiveView::poll`].
pub const MAX_PER_POLL: usize = 2000;

/// The live view.
pub struct LiveView {
    server: WebSocketServerHandle,
    scene: Scene,
    subscribers: Vec<Box<dyn AnySubscriber>>,
    /// Each chain's frames: the front camera's, and the back one's with a back chain.
    frames: Vec<(Chain, FrameSubscriber<ipc::Service>)>,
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
        // The frames topic admits a few subscribers (vision, black box, recorder…): without a
        // place the view goes on without that camera's images, and says so.
        let mut frames = Vec::new();
        if config.image_hz > 0.0 {
            for (chain, _) in config.chains() {
                let topic = chain.topic(CameraFrameTopic::NAME);
                match bus.slice_subscriber_at::<CameraFrameTopic>(topic) {
                    Ok(f) => frames.push((chain, f)),
                    Err(e) => tracing::warn!("no images of {topic}: {e}"),
                }
            }
        }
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

    /// Whether the view gets camera frames (of either camera).
    pub fn has_images(&self) -> bool {
        !self.frames.is_empty()
    }

    /// Converts what the subscribers hold (at most [`MAX_PER_POLL`] messages of each topic,
    /// so that no topic starves the others); `now_ns` (host monotonic) paces the 1 Hz scene.
    /// Returns the messages taken.
    pub fn poll(&mut self, now_ns: u64) -> Result<usize, ViewError> {
        let mut n = 0;
        for s in &mut self.subscribers {
            for _ in 0..MAX_PER_POLL {
                let Some(m) = s.receive()? else { break };
                self.scene.wire(m.topic, &m.bytes, m.header.t_publish_ns);
                n += 1;
            }
        }
        for (chain, frames) in &self.frames {
            // The newest frame is the one shown; the older ones are counted and let go.
            // At most two samples are held at once (the newest and the one received), which is
            // the bus's `subscriber_max_borrowed_samples`.
            let mut newest = None;
            for _ in 0..MAX_PER_POLL {
                let Some(f) = frames.receive()? else { break };
                if let Some(old) = newest.replace(f) {
                    self.scene.count_frame(*chain, old.header());
                }
                n += 1;
            }
            if let Some(f) = newest {
                let h = *f.header();
                self.scene.frame(*chain, &h, f.bytes(), h.msg.t_publish_ns);
            }
        }
        self.scene.tick(now_ns);
        Ok(n)
    }

    /// What was sent and lost.
    pub fn stats(&self) -> SceneStats {
        self.scene.stats()
    }

    /// Stops the server and waits for it, at most `timeout`: a client that never reads can hold
    /// its connection's close, and what is still running then is aborted (the shutdown handle
    /// dropped). Whether it stopped in time.
    pub fn stop(self, timeout: std::time::Duration) -> bool {
        let shutdown = self.server.stop();
        let waiter = std::thread::Builder::new()
            .name("view-stop".into())
            .spawn(move || {
                let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                    .enable_time()
                    .build()
                else {
                    // No runtime to wait on: the handle is dropped, which aborts the tasks.
                    return false;
                };
                rt.block_on(async { tokio::time::timeout(timeout, shutdown.wait()).await.is_ok() })
            });
        match waiter {
            Ok(w) => w.join().unwrap_or(false),
            Err(_) => false,
        }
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

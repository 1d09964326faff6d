//! The gateway node: register map v1 over Modbus TCP to the PLC (docs/gateway.md). Its
//! server runs on a thread of its own (tokio, one thread); the node's steps move `fusion/pose`
//! and `health` into the server's state and the PLC's commands onto `gateway/command`.

use crate::{Counters, Node, Step};
use agvloc_bus::{ipc, Bus};
use agvloc_gateway::bridge::Bridge;
use agvloc_gateway::{GatewayConfig, Shared};
use anyhow::Context;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The gateway node.
pub struct GatewayNode {
    bridge: Bridge<ipc::Service>,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    server: Option<std::thread::JoinHandle<std::io::Result<()>>>,
    local: SocketAddr,
    passes: u64,
}

impl GatewayNode {
    /// Binds `config.bind` and starts serving; the node on `bus` feeds the server.
    pub fn new(bus: &Bus<ipc::Service>, config: GatewayConfig) -> anyhow::Result<Self> {
        // The bus side first: a failure there must not leave a server holding the port.
        let bridge = Bridge::new(bus)?;
        let listener = std::net::TcpListener::bind(config.bind)
            .with_context(|| format!("the gateway cannot listen on {}", config.bind))?;
        let local = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let shared = Arc::new(Shared::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (s, c, st) = (shared.clone(), Arc::new(config), stop.clone());
        let server = std::thread::Builder::new()
            .name("node-gateway.modbus".into())
            .spawn(move || -> std::io::Result<()> {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()?;
                rt.block_on(async move {
                    let listener = tokio::net::TcpListener::from_std(listener)?;
                    let stopped = async move {
                        while !st.load(Ordering::SeqCst) {
                            tokio::time::sleep(Duration::from_millis(20)).await;
                        }
                    };
                    agvloc_gateway::server::serve(listener, c, s, stopped).await
                })
            })?;
        Ok(Self {
            bridge,
            shared,
            stop,
            server: Some(server),
            local,
            passes: 0,
        })
    }

    /// Where it serves (the port when `bind` asked for port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// The server's state and counters.
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }
}

impl Node for GatewayNode {
    fn name(&self) -> &'static str {
        "gateway"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        if self.server.as_ref().is_some_and(|s| s.is_finished()) {
            // The server ended by itself: its error is the node's.
            let r = self.server.take().map(|s| s.join());
            match r {
                Some(Ok(Err(e))) => anyhow::bail!("the Modbus server failed: {e}"),
                Some(Err(_)) => anyhow::bail!("the Modbus server panicked"),
                _ => anyhow::bail!("the Modbus server stopped"),
            }
        }
        self.passes += 1;
        if self.bridge.pass(&self.shared, now_ns)? {
            return Ok(Step::Busy);
        }
        std::thread::sleep(Duration::from_millis(1));
        Ok(Step::Idle)
    }

    fn counters(&self) -> Counters {
        let s = self.shared.stats.snapshot();
        let poses = self.shared.state.lock().map_or(0, |st| st.poses_received);
        Counters {
            connected: true,
            messages_in: poses,
            messages_out: s.requests,
            errors: s.exceptions + s.refused,
            last_error_code: 0,
        }
    }

    fn finish(&mut self, _now_ns: u64) -> anyhow::Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(s) = self.server.take() {
            match s.join() {
                Ok(r) => r.context("the Modbus server failed")?,
                Err(_) => anyhow::bail!("the Modbus server panicked"),
            }
        }
        Ok(())
    }
}

impl Drop for GatewayNode {
    fn drop(&mut self) {
        // A node dropped without finishing (a panic) still releases its port.
        self.stop.store(true, Ordering::SeqCst);
        if let Some(s) = self.server.take() {
            let _ = s.join();
        }
    }
}

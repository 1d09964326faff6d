//! The field-bus gateway: `fusion/pose` and `health` from the bus, register map v1 to the PLC
//! over Modbus TCP (docs/gateway.md). [`map`] turns one snapshot into registers (pure),
//! [`server`] serves them (tokio-modbus, hardened), [`bridge`] connects the bus: poses and
//! health in, commands of the command block out on `gateway/command`.
#![forbid(unsafe_code)]

pub mod bench;
pub mod client;
pub mod config;
pub mod map;
pub mod server;

pub use config::GatewayConfig;
pub use server::{Shared, Stats, StatsSnapshot};

/// The bus side of the gateway.
pub mod bridge {
    use crate::map::{result, Command, COMMAND_START, RESULT_REGISTER};
    use crate::server::Shared;
    use agvloc_bus::payload::{
        GatewayCommand, COMMAND_RESET_FILTER, COMMAND_SET_POSE, COMMAND_START_SEARCH,
    };
    use agvloc_bus::topic::{FusionPoseTopic, GatewayCommandTopic, HealthTopic};
    use agvloc_bus::{Bus, BusError, ServiceKind};
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    /// The `gateway/command` payload of a command.
    pub fn command_payload(c: &Command, sequence: u16) -> GatewayCommand {
        let mut p = GatewayCommand {
            sequence: u32::from(sequence),
            ..Default::default()
        };
        match *c {
            Command::SetPose { x_m, y_m, yaw_rad } => {
                p.command = COMMAND_SET_POSE;
                p.x_m = x_m;
                p.y_m = y_m;
                p.yaw_rad = yaw_rad;
            }
            Command::ResetFilter => p.command = COMMAND_RESET_FILTER,
            Command::StartTargetSearch => p.command = COMMAND_START_SEARCH,
        }
        p
    }

    /// The bus ports of the gateway: poses and health in, commands out.
    pub struct Bridge<S: ServiceKind> {
        poses: agvloc_bus::Subscriber<S, FusionPoseTopic>,
        health: agvloc_bus::Subscriber<S, HealthTopic>,
        commands: agvloc_bus::Publisher<S, GatewayCommandTopic>,
    }

    impl<S: ServiceKind> Bridge<S> {
        /// Opens the ports on `bus`.
        pub fn new(bus: &Bus<S>) -> Result<Self, BusError> {
            Ok(Self {
                poses: bus.subscriber()?,
                health: bus.subscriber()?,
                commands: bus.publisher()?,
            })
        }

        /// Moves what has arrived into `shared` and its commands onto the bus, once; `now_ns`
        /// stamps the commands. Whether anything arrived.
        pub fn pass(&mut self, shared: &Arc<Shared>, now_ns: u64) -> Result<bool, BusError> {
            let mut got = false;
            while let Some(m) = self.poses.receive()? {
                got = true;
                let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
                s.pose = Some((m.payload, m.header.t_event_ns, Instant::now()));
                s.poses_received += 1;
            }
            while let Some(m) = self.health.receive()? {
                got = true;
                let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
                s.health
                    .insert(m.payload.node_name(), (m.payload.status, Instant::now()));
            }
            let outbox = {
                let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
                std::mem::take(&mut s.outbox)
            };
            for (c, seq) in outbox {
                let published = self.commands.publish(now_ns, &command_payload(&c, seq));
                let delivered = published.is_ok() && self.commands.subscribers() > 0;
                let mut s = shared.state.lock().unwrap_or_else(|p| p.into_inner());
                // Only the newest command's result: a newer one may have been written since.
                if s.executed_sequence == Some(seq) {
                    let i = (RESULT_REGISTER - COMMAND_START) as usize;
                    s.command[i] = if delivered {
                        result::OK
                    } else {
                        result::NOT_DELIVERED
                    };
                }
                drop(s);
                tracing::info!(?c, seq, delivered, "gateway command");
                published?;
            }
            if !got {
                self.commands.update_connections()?;
            }
            Ok(got)
        }
    }

    /// Moves poses and health into `shared` and its commands onto the bus until `stop` says
    /// so; `poll` is how long one round waits when nothing came.
    pub fn run<S: ServiceKind>(
        bus: &Bus<S>,
        shared: &Arc<Shared>,
        stop: &dyn Fn() -> bool,
        poll: Duration,
    ) -> Result<(), BusError> {
        let mut bridge = Bridge::new(bus)?;
        while !stop() {
            if !bridge.pass(shared, bus.clock().now_ns())? {
                bus.wait(poll);
            }
        }
        Ok(())
    }
}

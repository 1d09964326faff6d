//! The PLC node: the PLC's odometry telegrams (UDP or TCP, docs/protocols.md §3) in, checked;
//! `plc/wheels`, `odometry/twist` (with a geometry) and the raw traffic `raw/plc` out.

use crate::{Counters, Node, Step};
use agvloc_bus::clock::Clock;
use agvloc_bus::payload::{MsgHeader, RawHeader, DIRECTION_RX};
use agvloc_bus::topic::{OdometryTwistTopic, PlcWheelsTopic, RawPlcTopic};
use agvloc_bus::{ipc, Bus, Publisher, SlicePublisher};
use agvloc_fusion::kinematics::{Geometry, OdometryConfig};
use agvloc_plc::receiver::{Framing, Receiver};
use agvloc_plc::{Accepted, PlcDecoder};
use agvloc_protocols::plc_telegram::Limits;
use std::sync::Arc;
use std::time::Duration;

/// `raw/plc` link tag of a datagram (the recording's, read back by [`crate::replay`]).
pub use crate::replay::{PLC_LINK_TCP, PLC_LINK_UDP};

/// The receiving side: a receiver, the decoder, and what was accepted in the last poll.
pub struct PlcLink {
    receiver: Box<dyn Receiver>,
    decoder: PlcDecoder,
    clock: Arc<dyn Clock>,
    connections: u64,
    accepted: Vec<Accepted>,
}

impl PlcLink {
    /// Telegrams from `receiver`, checked against `limits`, stamped on `clock` when the
    /// receiver does not know their reception time.
    pub fn new(receiver: Box<dyn Receiver>, limits: Limits, clock: Arc<dyn Clock>) -> Self {
        Self {
            receiver,
            decoder: PlcDecoder::new(limits),
            clock,
            connections: 0,
            accepted: Vec::new(),
        }
    }

    /// Waits up to `timeout` for a chunk and checks it: its bytes and reception time (none if
    /// nothing came). What it held is in [`Self::accepted`].
    pub fn poll(&mut self, timeout: Duration) -> anyhow::Result<Option<(Vec<u8>, u64)>> {
        self.accepted.clear();
        let Some(chunk) = self.receiver.next(timeout)? else {
            return Ok(None);
        };
        if self.receiver.connections() != self.connections {
            self.connections = self.receiver.connections();
            self.decoder.new_connection();
        }
        let t_rx = chunk.t_rx_ns.unwrap_or_else(|| self.clock.now_ns());
        match self.receiver.framing() {
            Framing::Datagram => self
                .accepted
                .extend(self.decoder.datagram(&chunk.bytes, t_rx)),
            Framing::Stream => self.decoder.stream(&chunk.bytes, t_rx, &mut self.accepted),
        }
        Ok(Some((chunk.bytes, t_rx)))
    }

    /// The telegrams the last poll accepted.
    pub fn accepted(&self) -> &[Accepted] {
        &self.accepted
    }

    /// The decoder (its counters, its clock fault).
    pub fn decoder(&self) -> &PlcDecoder {
        &self.decoder
    }

    /// The receiver (its address, connections, refusals).
    pub fn receiver(&self) -> &dyn Receiver {
        self.receiver.as_ref()
    }

    /// Every error of the decoder, summed.
    pub fn errors(&self) -> u64 {
        let e = self.decoder.errors();
        e.crc
            + e.magic
            + e.length
            + e.version
            + e.range
            + e.lost
            + e.duplicate
            + e.clock_frozen
            + e.clock_drift
    }
}

/// The PLC node.
pub struct PlcNode {
    quiet: crate::nodes::serial::Quiet,
    link: PlcLink,
    geometry: Option<Geometry>,
    wheels: Publisher<ipc::Service, PlcWheelsTopic>,
    twist: Publisher<ipc::Service, OdometryTwistTopic>,
    raw: SlicePublisher<ipc::Service, RawPlcTopic>,
    count: Option<u64>,
}

impl PlcNode {
    /// The node on `bus`: `link`'s telegrams out, with twists when `geometry` is given;
    /// it ends after `count` accepted telegrams if given.
    pub fn new(
        bus: &Bus<ipc::Service>,
        link: PlcLink,
        geometry: Option<Geometry>,
        count: Option<u64>,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            quiet: crate::nodes::serial::Quiet::new(crate::nodes::serial::SILENT_NS),
            wheels: bus.publisher()?,
            twist: bus.publisher()?,
            raw: bus.slice_publisher(8192)?,
            link,
            geometry,
            count,
        })
    }

    /// The link (what the last step accepted, the decoder's counters).
    pub fn link(&self) -> &PlcLink {
        &self.link
    }

    /// The link, the node done with.
    pub fn into_link(self) -> PlcLink {
        self.link
    }

    /// The geometry twists are computed with.
    pub fn geometry(&self) -> Option<&Geometry> {
        self.geometry.as_ref()
    }
}

impl Node for PlcNode {
    fn name(&self) -> &'static str {
        "plc"
    }

    fn step(&mut self, now_ns: u64) -> anyhow::Result<Step> {
        if self
            .count
            .is_some_and(|c| self.link.decoder.accepted() >= c)
            || self.link.receiver.ended()
        {
            return Ok(Step::Ended);
        }
        let polled = self.link.poll(Duration::from_millis(100))?;
        self.quiet.observe(now_ns, !self.link.accepted.is_empty());
        let Some((bytes, t_rx)) = polled else {
            return Ok(Step::Idle);
        };
        let header = RawHeader {
            msg: MsgHeader {
                t_event_ns: t_rx,
                ..Default::default()
            },
            direction: DIRECTION_RX,
            link: match self.link.receiver.framing() {
                Framing::Datagram => PLC_LINK_UDP,
                Framing::Stream => PLC_LINK_TCP,
            },
        };
        self.raw.publish(header, &bytes)?;
        for acc in &self.link.accepted {
            self.wheels
                .publish(acc.t_event_ns, &agvloc_plc::wheels(&acc.telegram))?;
            if let Some(g) = &self.geometry {
                let tw = agvloc_plc::twist(&acc.telegram, g, &OdometryConfig::default());
                self.twist.publish(acc.t_event_ns, &tw)?;
            }
        }
        Ok(Step::Busy)
    }

    fn counters(&self) -> Counters {
        let d = &self.link.decoder;
        Counters {
            // A PLC clock that is stopped or drifting, or a PLC silent for a second, is a
            // fault of the link.
            connected: d.clock_fault().is_none() && !self.quiet.silent(),
            messages_in: d.accepted(),
            messages_out: d.accepted(),
            errors: self.link.errors(),
            last_error_code: 0,
        }
    }
}

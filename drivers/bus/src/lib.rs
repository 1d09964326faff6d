//! agvloc's shared-memory bus: the topics and payloads of docs/design.md §2 over iceoryx2, typed
//! publisher and subscriber handles, and the one host clock every message is stamped with.
//!
//! A [`Bus`] is one iceoryx2 node in one *domain* (an iceoryx2 prefix, so that test runs and a
//! deployed system never see each other). Handles are typed by topic: a node writes
//! `bus.publisher::<FusionPoseTopic>()` and the service name, payload type and QoS come from the
//! topic. Production uses `ipc::Service` (between processes); unit tests use `local::Service`.
#![deny(unsafe_code)]

pub mod clock;
pub mod dynamic;
pub mod health;
pub mod payload;
pub mod topic;
pub mod wire;

use clock::Clock;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use payload::MsgHeader;
use std::marker::PhantomData;
use std::sync::Arc;
use std::time::Duration;
use topic::{CameraFrameTopic, Qos, SliceTopic, Topic};

pub use iceoryx2::prelude::{ipc, local, set_log_level as set_iceoryx2_log_level, LogLevel};
pub use iceoryx2::service::Service as ServiceKind;

/// What a publisher does when a subscriber's buffer is full.
///
/// A topic's overflow mode is fixed when its service is created, by whichever process creates
/// it first; others join it as it is. Live nodes create topics with safe overflow (a slow
/// subscriber loses its *oldest* messages, the sequence numbers show the gap, and no driver is
/// ever held up by a consumer). A replay creates the topics it publishes *without* overflow and
/// waits for slow subscribers instead, so that a recording replayed as fast as possible reaches
/// every consumer whole (start the replay before its consumers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Delivery {
    /// Never wait (drivers, nodes): on a topic without overflow, a full subscriber misses the
    /// new message instead.
    #[default]
    Live,
    /// Wait until every subscriber has room (replay). A subscriber that takes nothing for
    /// [`LOSSLESS_PATIENCE`] (a process that hangs or died) is skipped for that message.
    Lossless,
}

/// How long a [`Delivery::Lossless`] publisher waits for one subscriber to make room.
pub const LOSSLESS_PATIENCE: Duration = Duration::from_secs(10);

/// The domain used when none is given: `AGVLOC_BUS_DOMAIN`, else `agvloc`.
pub fn default_domain() -> String {
    std::env::var("AGVLOC_BUS_DOMAIN").unwrap_or_else(|_| "agvloc".to_owned())
}

/// Errors of the bus, each naming the topic it happened on.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The domain name cannot be used as a file-name prefix.
    #[error("bus domain {0:?} is invalid: use 1–32 letters, digits, '-' or '_'")]
    InvalidDomain(String),
    /// The iceoryx2 node could not be created.
    #[error("cannot create the bus node in domain {domain:?}: {reason}")]
    Node {
        /// The domain.
        domain: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// The service of a topic could not be opened or created (for example: another program
    /// created it with another payload type or smaller QoS).
    #[error("topic {topic}: cannot open or create the service: {reason}")]
    Service {
        /// The topic.
        topic: &'static str,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A publisher or subscriber port could not be created (too many of them, out of memory).
    #[error("topic {topic}: cannot create a {port}: {reason}")]
    Port {
        /// The topic.
        topic: &'static str,
        /// "publisher" or "subscriber".
        port: &'static str,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A message could not be loaned or sent.
    #[error("topic {topic}: publish failed: {reason}")]
    Publish {
        /// The topic.
        topic: &'static str,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A message holds a NaN or an infinity: it is not published (a consumer would take it as
    /// a number), the publisher must flag the value invalid instead.
    #[error("topic {topic}: not published: field {field} is not a finite number")]
    NotFinite {
        /// The topic.
        topic: &'static str,
        /// The first field found holding a NaN or ∞.
        field: &'static str,
    },
    /// A message could not be received.
    #[error("topic {topic}: receive failed: {reason}")]
    Receive {
        /// The topic.
        topic: &'static str,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A slice (frame, raw chunk) does not match its header or exceeds the publisher's capacity.
    #[error("topic {topic}: {reason}")]
    BadSlice {
        /// The topic.
        topic: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Services could not be listed.
    #[error("cannot list the services of domain {domain:?}: {reason}")]
    List {
        /// The domain.
        domain: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// No topic has this name.
    #[error("no topic {topic:?}; the topics are: {known}")]
    UnknownTopic {
        /// The name asked for.
        topic: String,
        /// The known names.
        known: String,
    },
}

fn config_for(domain: &str) -> Result<Config, BusError> {
    let valid = !domain.is_empty()
        && domain.len() <= 32
        && domain
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if !valid {
        return Err(BusError::InvalidDomain(domain.to_owned()));
    }
    let mut config = Config::default();
    config.global.prefix = FileName::new(format!("agvloc_{domain}_").as_bytes())
        .map_err(|_| BusError::InvalidDomain(domain.to_owned()))?;
    Ok(config)
}

type PortFactoryOf<S, P, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, P, H>;

/// Applies a topic's QoS to a service builder, every setting stated.
fn with_qos<P, H, S>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>,
    qos: Qos,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>
where
    P: std::fmt::Debug + IceoryxSend + ?Sized,
    H: std::fmt::Debug + ZeroCopySend,
    S: ServiceKind,
{
    with_qos_joining(b, qos).enable_safe_overflow(qos.safe_overflow)
}

/// A publisher builder set for `delivery`, every setting stated.
fn with_delivery<P, H, S>(
    b: iceoryx2::service::port_factory::publisher::PortFactoryPublisher<'_, S, P, H>,
    delivery: Delivery,
) -> iceoryx2::service::port_factory::publisher::PortFactoryPublisher<'_, S, P, H>
where
    P: std::fmt::Debug + IceoryxSend + ?Sized,
    H: std::fmt::Debug + ZeroCopySend,
    S: ServiceKind,
{
    use iceoryx2::port::{BackpressureAction, BackpressureInfo};
    match delivery {
        Delivery::Live => b.backpressure_strategy(BackpressureStrategy::DiscardData),
        Delivery::Lossless => b
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(|info: &BackpressureInfo| {
                if info.elapsed_time > LOSSLESS_PATIENCE {
                    BackpressureAction::DiscardData
                } else {
                    BackpressureAction::Retry
                }
            }),
    }
}

/// The QoS a joiner requires of an existing service: everything but its overflow mode, which
/// its creator chose (see [`Delivery`]).
fn with_qos_joining<P, H, S>(
    b: iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>,
    qos: Qos,
) -> iceoryx2::service::builder::publish_subscribe::Builder<P, H, S>
where
    P: std::fmt::Debug + IceoryxSend + ?Sized,
    H: std::fmt::Debug + ZeroCopySend,
    S: ServiceKind,
{
    b.history_size(qos.history)
        .subscriber_max_buffer_size(qos.buffer)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .subscriber_max_borrowed_samples(2)
}

/// Opens a topic's service as it exists, or creates it with the topic's QoS (without overflow
/// for a [`Delivery::Lossless`] creator). `$make` builds a fresh service builder (a macro, as
/// iceoryx2's builders for sized and slice payloads are different impls).
macro_rules! join_or_create {
    ($topic:expr, $qos:expr, $delivery:expr, $make:expr) => {{
        use iceoryx2::service::builder::publish_subscribe::{
            PublishSubscribeCreateError as C, PublishSubscribeOpenError as O,
        };
        let (topic, qos): (&'static str, Qos) = ($topic, $qos);
        let create_qos = Qos {
            safe_overflow: qos.safe_overflow && $delivery == Delivery::Live,
            ..qos
        };
        let mut result = Err(BusError::Service {
            topic,
            reason: "the service could be neither opened nor created".to_owned(),
        });
        // Creation races with other processes: rounds of open, else create.
        for _ in 0..1000 {
            match with_qos_joining($make, qos).open() {
                Ok(f) => {
                    result = Ok(f);
                    break;
                }
                Err(O::DoesNotExist) => {}
                Err(O::HangsInCreation | O::IsMarkedForDestruction) => {
                    std::thread::sleep(Duration::from_millis(1));
                    continue;
                }
                Err(e) => {
                    result = Err(Self::open_err(topic)(e));
                    break;
                }
            }
            match with_qos($make, create_qos).create() {
                Ok(f) => {
                    result = Ok(f);
                    break;
                }
                Err(C::AlreadyExists | C::IsBeingCreatedByAnotherInstance) => {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => {
                    result = Err(Self::open_err(topic)(e));
                    break;
                }
            }
        }
        result
    }};
}

/// A topic as `agvloc bus list` shows it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct TopicInfo {
    /// Service name.
    pub name: String,
    /// Processes (iceoryx2 nodes) attached, alive or not yet cleaned up.
    pub nodes: usize,
    /// Payload type name.
    pub payload_type: String,
}

/// One node on the bus, with its clock.
pub struct Bus<S: ServiceKind = ipc::Service> {
    node: Node<S>,
    clock: Arc<dyn Clock>,
    domain: String,
}

impl<S: ServiceKind> Bus<S> {
    /// Joins `domain` as a node called `name`, stamping messages with `clock`.
    pub fn open(domain: &str, name: &str, clock: Arc<dyn Clock>) -> Result<Self, BusError> {
        let config = config_for(domain)?;
        let node_err = |reason: String| BusError::Node {
            domain: domain.to_owned(),
            reason,
        };
        let node_name = NodeName::new(name).map_err(|e| node_err(format!("node name: {e:?}")))?;
        // Signals belong to the program, not to the bus: a process decides itself how it stops.
        let node = NodeBuilder::new()
            .config(&config)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        Ok(Self {
            node,
            clock,
            domain: domain.to_owned(),
        })
    }

    /// The domain this node is in.
    pub fn domain(&self) -> &str {
        &self.domain
    }

    /// The clock messages are stamped with.
    pub fn clock(&self) -> &Arc<dyn Clock> {
        &self.clock
    }

    /// Sleeps for `timeout`. A signal does not cut it short or make it fail (iceoryx2's node
    /// wait would): how a program stops on a signal is the program's decision.
    pub fn wait(&self, timeout: Duration) {
        std::thread::sleep(timeout);
    }

    /// Releases the resources of nodes whose process died (their ports, the samples they held)
    /// and returns how many were cleaned up.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }

    fn service_name(topic: &'static str) -> Result<ServiceName, BusError> {
        ServiceName::new(topic).map_err(|e| BusError::Service {
            topic,
            reason: format!("{e:?}"),
        })
    }

    fn open_err<E: std::fmt::Debug>(topic: &'static str) -> impl FnOnce(E) -> BusError {
        move |e| BusError::Service {
            topic,
            reason: format!("{e:?}"),
        }
    }

    fn port_err<E: std::fmt::Debug>(
        topic: &'static str,
        port: &'static str,
    ) -> impl FnOnce(E) -> BusError {
        move |e| BusError::Port {
            topic,
            port,
            reason: format!("{e:?}"),
        }
    }

    /// `name` checked to be `T`'s, or its back chain name ([`topic::Chain::topic`]).
    fn name_of(base: &'static str, name: &'static str) -> Result<&'static str, BusError> {
        if topic::base_topic(name) == base {
            Ok(name)
        } else {
            Err(BusError::Service {
                topic: name,
                reason: format!("not a name of topic {base}"),
            })
        }
    }

    fn fixed_service<T: Topic>(
        &self,
        at: &'static str,
        delivery: Delivery,
    ) -> Result<PortFactoryOf<S, T::Payload, MsgHeader>, BusError> {
        let at = Self::name_of(T::NAME, at)?;
        let name = Self::service_name(at)?;
        join_or_create!(at, T::QOS, delivery, {
            self.node
                .service_builder(&name)
                .publish_subscribe::<T::Payload>()
                .user_header::<MsgHeader>()
        })
    }

    fn slice_service<T: SliceTopic>(
        &self,
        at: &'static str,
        delivery: Delivery,
    ) -> Result<PortFactoryOf<S, [u8], T::Header>, BusError> {
        let at = Self::name_of(T::NAME, at)?;
        let name = Self::service_name(at)?;
        join_or_create!(at, T::QOS, delivery, {
            self.node
                .service_builder(&name)
                .publish_subscribe::<[u8]>()
                .user_header::<T::Header>()
        })
    }

    /// A publisher on topic `T` that never waits ([`Delivery::Live`]).
    pub fn publisher<T: Topic>(&self) -> Result<Publisher<S, T>, BusError> {
        self.publisher_with::<T>(Delivery::Live)
    }

    /// A publisher on topic `T` with the given delivery.
    pub fn publisher_with<T: Topic>(
        &self,
        delivery: Delivery,
    ) -> Result<Publisher<S, T>, BusError> {
        self.publisher_at::<T>(T::NAME, delivery)
    }

    /// A publisher of topic `T` under the name `at`: `T`'s own, or a camera chain's
    /// ([`topic::Chain::topic`]); any other name is refused.
    pub fn publisher_at<T: Topic>(
        &self,
        at: &'static str,
        delivery: Delivery,
    ) -> Result<Publisher<S, T>, BusError> {
        let service = self.fixed_service::<T>(at, delivery)?;
        let port = with_delivery(service.publisher_builder(), delivery)
            .max_loaned_samples(2)
            .create()
            .map_err(Self::port_err(at, "publisher"))?;
        Ok(Publisher {
            port,
            service,
            seq: 0,
            clock: self.clock.clone(),
            name: at,
            _topic: PhantomData,
        })
    }

    /// A subscriber on topic `T`; it receives the topic's history on joining.
    pub fn subscriber<T: Topic>(&self) -> Result<Subscriber<S, T>, BusError> {
        self.subscriber_at::<T>(T::NAME)
    }

    /// A subscriber of topic `T` under the name `at` (see [`Self::publisher_at`]).
    pub fn subscriber_at<T: Topic>(&self, at: &'static str) -> Result<Subscriber<S, T>, BusError> {
        let port = self
            .fixed_service::<T>(at, Delivery::Live)?
            .subscriber_builder()
            .create()
            .map_err(Self::port_err(at, "subscriber"))?;
        Ok(Subscriber {
            port,
            name: at,
            _topic: PhantomData,
        })
    }

    /// A publisher of the slice topic `T` for slices of at most `max_bytes` that never waits.
    pub fn slice_publisher<T: SliceTopic>(
        &self,
        max_bytes: usize,
    ) -> Result<SlicePublisher<S, T>, BusError> {
        self.slice_publisher_with::<T>(max_bytes, Delivery::Live)
    }

    /// A publisher of the slice topic `T` with the given delivery.
    pub fn slice_publisher_with<T: SliceTopic>(
        &self,
        max_bytes: usize,
        delivery: Delivery,
    ) -> Result<SlicePublisher<S, T>, BusError> {
        self.slice_publisher_at::<T>(T::NAME, max_bytes, delivery, 2)
    }

    /// A live publisher of the slice topic `T` that may hold up to `loans` loans at once
    /// ([`SlicePublisher::loan`]): a camera keeps its whole stream-buffer pool on loan.
    pub fn slice_publisher_loans<T: SliceTopic>(
        &self,
        max_bytes: usize,
        loans: usize,
    ) -> Result<SlicePublisher<S, T>, BusError> {
        self.slice_publisher_at::<T>(T::NAME, max_bytes, Delivery::Live, loans)
    }

    /// A publisher of the slice topic `T` under the name `at` (see [`Self::publisher_at`]),
    /// holding up to `loans` loans at once (at least one).
    pub fn slice_publisher_at<T: SliceTopic>(
        &self,
        at: &'static str,
        max_bytes: usize,
        delivery: Delivery,
        loans: usize,
    ) -> Result<SlicePublisher<S, T>, BusError> {
        let service = self.slice_service::<T>(at, delivery)?;
        let port = with_delivery(service.publisher_builder(), delivery)
            .initial_max_slice_len(max_bytes)
            .max_loaned_samples(loans.max(1))
            .create()
            .map_err(Self::port_err(at, "publisher"))?;
        Ok(SlicePublisher {
            port,
            service,
            max_bytes,
            seq: 0,
            clock: self.clock.clone(),
            name: at,
        })
    }

    /// A subscriber of the slice topic `T`.
    pub fn slice_subscriber<T: SliceTopic>(&self) -> Result<SliceSubscriber<S, T>, BusError> {
        self.slice_subscriber_at::<T>(T::NAME)
    }

    /// A subscriber of the slice topic `T` under the name `at` (see [`Self::publisher_at`]).
    pub fn slice_subscriber_at<T: SliceTopic>(
        &self,
        at: &'static str,
    ) -> Result<SliceSubscriber<S, T>, BusError> {
        let port = self
            .slice_service::<T>(at, Delivery::Live)?
            .subscriber_builder()
            .create()
            .map_err(Self::port_err(at, "subscriber"))?;
        Ok(SliceSubscriber { port, name: at })
    }

    /// A publisher of `camera/frame` for frames of at most `max_bytes` pixel bytes.
    pub fn frame_publisher(&self, max_bytes: usize) -> Result<FramePublisher<S>, BusError> {
        self.slice_publisher::<CameraFrameTopic>(max_bytes)
    }

    /// A subscriber of `camera/frame`.
    pub fn frame_subscriber(&self) -> Result<FrameSubscriber<S>, BusError> {
        self.slice_subscriber::<CameraFrameTopic>()
    }

    /// The services that exist in `domain`, by name.
    pub fn list(domain: &str) -> Result<Vec<TopicInfo>, BusError> {
        let config = config_for(domain)?;
        let mut out = Vec::new();
        S::list(&config, |details| {
            let s = &details.static_details;
            if let iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(ps) =
                s.messaging_pattern()
            {
                out.push(TopicInfo {
                    name: s.name().to_string(),
                    nodes: details.dynamic_details.as_ref().map_or(0, |d| d.nodes.len()),
                    payload_type: ps.message_type_details().payload.type_name().to_string(),
                });
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::List {
            domain: domain.to_owned(),
            reason: format!("{e:?}"),
        })?;
        out.sort_by(|a, b| a.name.cmp(&b.name));
        Ok(out)
    }
}

/// A message as received: header and a copy of the payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Message<P> {
    /// Sequence number and times.
    pub header: MsgHeader,
    /// The payload.
    pub payload: P,
}

/// A typed publisher of topic `T`.
pub struct Publisher<S: ServiceKind, T: Topic> {
    port: IoxPublisher<S, T::Payload, MsgHeader>,
    service: PortFactoryOf<S, T::Payload, MsgHeader>,
    seq: u64,
    clock: Arc<dyn Clock>,
    name: &'static str,
    _topic: PhantomData<T>,
}

impl<S: ServiceKind, T: Topic> Publisher<S, T> {
    /// The topic's name on the bus: `T`'s, or a camera chain's.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Publishes `payload` describing an event at `t_event_ns`; the sequence number and publish
    /// time are filled in. Returns the header sent.
    pub fn publish(
        &mut self,
        t_event_ns: u64,
        payload: &T::Payload,
    ) -> Result<MsgHeader, BusError> {
        let header = MsgHeader {
            seq: self.seq,
            t_event_ns,
            t_publish_ns: self.clock.now_ns(),
        };
        self.publish_with_header(header, payload)?;
        Ok(header)
    }

    /// Publishes with a header given whole (replay re-publishes recorded headers unchanged).
    pub fn publish_with_header(
        &mut self,
        header: MsgHeader,
        payload: &T::Payload,
    ) -> Result<(), BusError> {
        use crate::wire::WireField;
        if !payload.is_finite() {
            return Err(BusError::NotFinite {
                topic: self.name,
                field: payload.first_non_finite().unwrap_or("?"),
            });
        }
        let mut sample = self.port.loan_uninit().map_err(publish_error(self.name))?;
        *sample.user_header_mut() = header;
        sample
            .write_payload(*payload)
            .send()
            .map_err(publish_error(self.name))?;
        self.seq = header.seq.wrapping_add(1);
        Ok(())
    }

    /// Subscribers currently connected to the topic.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Whether the topic drops a full subscriber's oldest messages (created by a live node)
    /// rather than holding a [`Delivery::Lossless`] publisher until it has room.
    pub fn overflows(&self) -> bool {
        self.service.static_config().has_safe_overflow()
    }

    /// Connects subscribers that joined since the last send and hands them the history; a
    /// publisher loop calls it while it has nothing to send.
    pub fn update_connections(&self) -> Result<(), BusError> {
        self.port
            .update_connections()
            .map_err(publish_error(self.name))
    }
}

/// The error of a failed loan, send or connection update of a publisher of `topic`: iceoryx2's
/// error, as it describes itself.
fn publish_error<E: std::fmt::Debug>(topic: &'static str) -> impl Fn(E) -> BusError {
    move |e| BusError::Publish {
        topic,
        reason: format!("{e:?}"),
    }
}

/// A typed subscriber of topic `T`.
pub struct Subscriber<S: ServiceKind, T: Topic> {
    port: IoxSubscriber<S, T::Payload, MsgHeader>,
    name: &'static str,
    _topic: PhantomData<T>,
}

impl<S: ServiceKind, T: Topic> Subscriber<S, T> {
    /// The topic's name on the bus: `T`'s, or a camera chain's.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// The oldest unread message, if any.
    pub fn receive(&self) -> Result<Option<Message<T::Payload>>, BusError> {
        let sample = self.port.receive().map_err(|e| BusError::Receive {
            topic: self.name,
            reason: format!("{e:?}"),
        })?;
        Ok(sample.map(|s| Message {
            header: *s.user_header(),
            payload: *s.payload(),
        }))
    }
}

/// A publisher of a slice topic (frames, raw device traffic).
pub struct SlicePublisher<S: ServiceKind, T: SliceTopic> {
    port: IoxPublisher<S, [u8], T::Header>,
    service: PortFactoryOf<S, [u8], T::Header>,
    max_bytes: usize,
    seq: u64,
    clock: Arc<dyn Clock>,
    name: &'static str,
}

/// The publisher of `camera/frame`.
pub type FramePublisher<S> = SlicePublisher<S, CameraFrameTopic>;

impl<S: ServiceKind, T: SliceTopic> SlicePublisher<S, T> {
    /// The topic's name on the bus: `T`'s, or a camera chain's.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// Copies `bytes` once into shared memory and publishes them with `header`; the header's
    /// sequence number and publish time are filled in (the publish time is taken after the
    /// copy, just before the send). Returns the header sent.
    pub fn publish(&mut self, mut header: T::Header, bytes: &[u8]) -> Result<T::Header, BusError> {
        T::msg_mut(&mut header).seq = self.seq;
        self.publish_inner(header, bytes, true)
    }

    /// Publishes with a header given whole (replay).
    pub fn publish_with_header(
        &mut self,
        header: T::Header,
        bytes: &[u8],
    ) -> Result<T::Header, BusError> {
        self.publish_inner(header, bytes, false)
    }

    fn publish_inner(
        &mut self,
        mut header: T::Header,
        bytes: &[u8],
        stamp: bool,
    ) -> Result<T::Header, BusError> {
        let bad = |reason: String| BusError::BadSlice {
            topic: self.name,
            reason,
        };
        T::check(&header, bytes.len()).map_err(bad)?;
        if !crate::wire::WireField::is_finite(&header) {
            return Err(BusError::NotFinite {
                topic: self.name,
                field: crate::wire::WireField::first_non_finite(&header).unwrap_or("?"),
            });
        }
        if bytes.len() > self.max_bytes {
            return Err(bad(format!(
                "{} bytes exceed the publisher's capacity of {} bytes",
                bytes.len(),
                self.max_bytes
            )));
        }
        let sample = self
            .port
            .loan_slice_uninit(bytes.len())
            .map_err(publish_error(self.name))?;
        let mut sample = sample.write_from_slice(bytes);
        if stamp {
            T::msg_mut(&mut header).t_publish_ns = self.clock.now_ns();
        }
        *sample.user_header_mut() = header;
        sample.send().map_err(publish_error(self.name))?;
        self.seq = T::msg(&header).seq.wrapping_add(1);
        Ok(header)
    }

    /// Loans `len` bytes of shared memory for a message that a device will write in place
    /// (zero copy: a camera's stream buffer *is* the message). Send it with
    /// [`Self::send_loan`]; a loan dropped unsent returns to the pool. At most as many loans
    /// as the publisher was created with ([`Bus::slice_publisher_loans`]) may be out at once.
    pub fn loan(&mut self, len: usize) -> Result<SliceLoan<S, T>, BusError> {
        if len > self.max_bytes {
            return Err(BusError::BadSlice {
                topic: self.name,
                reason: format!(
                    "a loan of {len} bytes exceeds the publisher's capacity of {} bytes",
                    self.max_bytes
                ),
            });
        }
        let sample = self
            .port
            .loan_slice_uninit(len)
            .map_err(publish_error(self.name))?;
        Ok(SliceLoan { sample })
    }

    /// Publishes a loan whose bytes were written in place, with `header` (its sequence number
    /// and publish time filled in), without copying them. The header must describe exactly
    /// the loan's length. Returns the header sent.
    pub fn send_loan(
        &mut self,
        loan: WrittenLoan<S, T>,
        mut header: T::Header,
    ) -> Result<T::Header, BusError> {
        let mut sample = loan.sample;
        T::check(&header, sample.payload().len()).map_err(|reason| BusError::BadSlice {
            topic: self.name,
            reason,
        })?;
        if !crate::wire::WireField::is_finite(&header) {
            return Err(BusError::NotFinite {
                topic: self.name,
                field: crate::wire::WireField::first_non_finite(&header).unwrap_or("?"),
            });
        }
        T::msg_mut(&mut header).seq = self.seq;
        T::msg_mut(&mut header).t_publish_ns = self.clock.now_ns();
        *sample.user_header_mut() = header;
        sample.send().map_err(publish_error(self.name))?;
        self.seq = T::msg(&header).seq.wrapping_add(1);
        Ok(header)
    }

    /// Subscribers currently connected.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Whether the topic drops a full subscriber's oldest messages (see [`Publisher::overflows`]).
    pub fn overflows(&self) -> bool {
        self.service.static_config().has_safe_overflow()
    }

    /// Connects subscribers that joined since the last send and hands them the topic's
    /// history (`log` keeps one; frames and raw chunks none).
    pub fn update_connections(&self) -> Result<(), BusError> {
        self.port
            .update_connections()
            .map_err(publish_error(self.name))
    }
}

/// Shared memory loaned for one slice message, not yet written ([`SlicePublisher::loan`]).
pub struct SliceLoan<S: ServiceKind, T: SliceTopic> {
    sample: iceoryx2::sample_mut_uninit::SampleMutUninit<S, [std::mem::MaybeUninit<u8>], T::Header>,
}

impl<S: ServiceKind, T: SliceTopic> SliceLoan<S, T> {
    /// Where the bytes go: valid for writes of [`Self::len`] bytes while the loan lives, at an
    /// address that does not move (it is in the shared-memory segment).
    pub fn as_mut_ptr(&mut self) -> *mut u8 {
        self.sample.payload_mut().as_mut_ptr().cast()
    }

    /// The loan's length, bytes.
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    /// Whether the loan is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Fills the loan by copying `bytes` (of exactly its length) into it.
    pub fn write_from(self, bytes: &[u8]) -> Result<WrittenLoan<S, T>, BusError> {
        if bytes.len() != self.len() {
            return Err(BusError::BadSlice {
                topic: T::NAME,
                reason: format!("{} bytes for a loan of {}", bytes.len(), self.len()),
            });
        }
        Ok(WrittenLoan {
            sample: self.sample.write_from_slice(bytes),
        })
    }

    /// The loan as written by someone else through [`Self::as_mut_ptr`].
    ///
    /// # Safety
    /// Every byte of the loan must have been written (a device's completed frame), and no
    /// writer may still hold the pointer.
    #[allow(unsafe_code)]
    pub unsafe fn assume_written(self) -> WrittenLoan<S, T> {
        WrittenLoan {
            // SAFETY: the caller guarantees every byte was written; `u8` has no invalid values.
            sample: unsafe { self.sample.assume_init() },
        }
    }
}

/// A loan whose bytes are written, ready for [`SlicePublisher::send_loan`].
pub struct WrittenLoan<S: ServiceKind, T: SliceTopic> {
    sample: iceoryx2::sample_mut::SampleMut<S, [u8], T::Header>,
}

impl<S: ServiceKind, T: SliceTopic> WrittenLoan<S, T> {
    /// The bytes, in place in shared memory.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
}

/// A slice message in shared memory, borrowed until dropped.
pub struct SliceSample<S: ServiceKind, T: SliceTopic> {
    sample: Sample<S, [u8], T::Header>,
}

/// A frame in shared memory, borrowed until dropped.
pub type Frame<S> = SliceSample<S, CameraFrameTopic>;

impl<S: ServiceKind, T: SliceTopic> SliceSample<S, T> {
    /// The header.
    pub fn header(&self) -> &T::Header {
        self.sample.user_header()
    }
    /// The bytes (a frame's pixels), in place in shared memory.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
    /// The pixels of a frame: the same as [`Self::bytes`].
    pub fn pixels(&self) -> &[u8] {
        self.sample.payload()
    }
}

/// A subscriber of a slice topic.
pub struct SliceSubscriber<S: ServiceKind, T: SliceTopic> {
    port: IoxSubscriber<S, [u8], T::Header>,
    name: &'static str,
}

/// A subscriber of `camera/frame`.
pub type FrameSubscriber<S> = SliceSubscriber<S, CameraFrameTopic>;

impl<S: ServiceKind, T: SliceTopic> SliceSubscriber<S, T> {
    /// The topic's name on the bus: `T`'s, or a camera chain's.
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// The oldest unread message, if any, without copying it.
    pub fn receive(&self) -> Result<Option<SliceSample<S, T>>, BusError> {
        let sample = self.port.receive().map_err(|e| BusError::Receive {
            topic: self.name,
            reason: format!("{e:?}"),
        })?;
        Ok(sample.map(|sample| SliceSample { sample }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use crate::payload::*;
    use crate::topic::*;

    fn bus(domain: &str, clock: Arc<ManualClock>) -> Bus<local::Service> {
        let domain = format!("t{}_{domain}", std::process::id());
        Bus::open(&domain, "test", clock).unwrap()
    }

    #[test]
    fn a_lossless_publisher_waits_for_a_slow_subscriber_and_loses_nothing() {
        // The publisher creates the topic (without overflow); a subscriber in another thread
        // takes its messages slowly; four buffers' worth all arrive, in order.
        let b = bus("lossless", Arc::new(ManualClock::new(0)));
        let domain = b.domain().to_owned();
        let mut p = b
            .publisher_with::<FusionPoseTopic>(Delivery::Lossless)
            .unwrap();
        assert!(!p.overflows());
        let n = 4 * FusionPoseTopic::QOS.buffer as u64;
        let reader = std::thread::spawn(move || {
            let b = Bus::<local::Service>::open(&domain, "slow", Arc::new(ManualClock::new(0)))
                .unwrap();
            let s = b.subscriber::<FusionPoseTopic>().unwrap();
            let mut seqs = Vec::new();
            while (seqs.len() as u64) < n {
                match s.receive().unwrap() {
                    Some(m) => seqs.push(m.header.seq),
                    None => std::thread::yield_now(),
                }
                std::thread::sleep(Duration::from_micros(50));
            }
            seqs
        });
        while p.subscribers() == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
        for k in 0..n {
            p.publish(k, &FusionPose::default()).unwrap();
        }
        let seqs = reader.join().unwrap();
        assert_eq!(seqs, (0..n).collect::<Vec<_>>());
        // A live node joining the topic takes it as it is.
        let live = b.publisher::<FusionPoseTopic>().unwrap();
        assert!(!live.overflows());
        // A topic a live node created first overflows, whoever joins later.
        let l = b.publisher::<ImuSampleTopic>().unwrap();
        let r = b
            .publisher_with::<ImuSampleTopic>(Delivery::Lossless)
            .unwrap();
        assert!(l.overflows() && r.overflows());
    }

    #[test]
    fn each_camera_chain_has_its_own_topics_and_shares_vision_pose() {
        let b = bus("chains", Arc::new(ManualClock::new(0)));
        let back = Chain::Back.topic(PlatformStateTopic::NAME);
        assert_eq!(back, "back/platform/state");
        assert_eq!(
            Chain::Front.topic(PlatformStateTopic::NAME),
            "platform/state"
        );
        assert_eq!(Chain::Back.topic(VisionPoseTopic::NAME), "vision/pose");
        assert_eq!(Chain::Back.node("vision"), "back-vision");
        assert_eq!(Chain::of_camera(1), Some(Chain::Back));
        assert_eq!(Chain::of_camera(2), None);
        let mut p = b
            .publisher_at::<PlatformStateTopic>(back, Delivery::Live)
            .unwrap();
        assert_eq!(p.name(), back);
        let front = b.subscriber::<PlatformStateTopic>().unwrap();
        let rear = b.subscriber_at::<PlatformStateTopic>(back).unwrap();
        let state = PlatformState {
            angle_deg: 181.5,
            ..Default::default()
        };
        p.publish(7, &state).unwrap();
        assert_eq!(rear.receive().unwrap().unwrap().payload, state);
        assert!(
            front.receive().unwrap().is_none(),
            "the front chain's topic is apart"
        );
        // The back frames are a frame topic of their own.
        let mut f = b
            .slice_publisher_at::<CameraFrameTopic>(
                Chain::Back.topic(CameraFrameTopic::NAME),
                16,
                Delivery::Live,
                1,
            )
            .unwrap();
        let fs = b.frame_subscriber().unwrap();
        let header = FrameHeader {
            width: 4,
            height: 4,
            pixel_format: PIXEL_FORMAT_MONO8,
            ..Default::default()
        };
        f.publish(header, &[0; 16]).unwrap();
        assert!(fs.receive().unwrap().is_none());
        // A name that is not the topic's is refused, with the name.
        let e = b
            .subscriber_at::<PlatformStateTopic>("back/vision/blobs")
            .err()
            .unwrap();
        assert!(e.to_string().contains("back/vision/blobs"), "{e}");
        assert!(b
            .subscriber_at::<PlatformStateTopic>("platform/other")
            .is_err());
    }

    #[test]
    fn a_nan_or_infinity_is_never_published() {
        let b = bus("nan", Arc::new(ManualClock::new(0)));
        let mut p = b.publisher::<FusionPoseTopic>().unwrap();
        let s = b.subscriber::<FusionPoseTopic>().unwrap();
        let mut pose = FusionPose::default();
        pose.covariance[4] = f64::NAN;
        let e = p.publish(1, &pose).unwrap_err();
        assert!(
            matches!(
                e,
                BusError::NotFinite {
                    topic: "fusion/pose",
                    field: "covariance"
                }
            ),
            "{e}"
        );
        pose.covariance[4] = 0.0;
        pose.omega_radps = f64::INFINITY;
        assert!(p.publish(2, &pose).is_err());
        assert!(s.receive().unwrap().is_none(), "nothing went out");
        let mut f = b.frame_publisher(16).unwrap();
        let header = FrameHeader {
            width: 4,
            height: 4,
            pixel_format: PIXEL_FORMAT_MONO8,
            exposure_us: f32::NAN,
            ..Default::default()
        };
        assert!(matches!(
            f.publish(header, &[0; 16]),
            Err(BusError::NotFinite {
                field: "exposure_us",
                ..
            })
        ));
    }

    #[test]
    fn publish_receive_with_header_and_sequence() {
        let clock = Arc::new(ManualClock::new(1_000));
        let b = bus("pr", clock.clone());
        let mut p = b.publisher::<VisionPoseTopic>().unwrap();
        let s = b.subscriber::<VisionPoseTopic>().unwrap();
        for k in 0..3u32 {
            clock.advance_ns(10);
            let pose = VisionPose {
                x_m: f64::from(k),
                leds_used: 16,
                ..Default::default()
            };
            p.publish(500 + u64::from(k), &pose).unwrap();
        }
        for k in 0..3u64 {
            let m = s.receive().unwrap().unwrap();
            assert_eq!(m.header.seq, k);
            assert_eq!(m.header.t_event_ns, 500 + k);
            assert_eq!(m.header.t_publish_ns, 1_010 + 10 * k);
            assert_eq!(m.payload.x_m, k as f64);
        }
        assert!(s.receive().unwrap().is_none());
    }

    #[test]
    fn late_subscriber_gets_history_and_overflow_drops_oldest() {
        let b = bus("hist", Arc::new(ManualClock::new(0)));
        let mut p = b.publisher::<FusionPoseTopic>().unwrap();
        for k in 0..5 {
            p.publish(k, &FusionPose::default()).unwrap();
        }
        let late = b.subscriber::<FusionPoseTopic>().unwrap();
        p.update_connections().unwrap();
        let m = late.receive().unwrap().unwrap();
        assert_eq!(m.header.seq, 4, "history of 1 delivers the newest");
        assert!(late.receive().unwrap().is_none());

        let buffer = FusionPoseTopic::QOS.buffer as u64;
        for k in 0..buffer + 10 {
            p.publish(100 + k, &FusionPose::default()).unwrap();
        }
        let first = late.receive().unwrap().unwrap();
        assert_eq!(first.header.seq, 5 + 10, "the 10 oldest were dropped");
    }

    #[test]
    fn frames_roundtrip_zero_copy_and_bad_frames_are_refused() {
        let b = bus("frame", Arc::new(ManualClock::new(7)));
        let mut p = b.frame_publisher(64 * 32).unwrap();
        let s = b.frame_subscriber().unwrap();
        let header = FrameHeader {
            width: 64,
            height: 32,
            pixel_format: PIXEL_FORMAT_MONO8,
            exposure_us: 300.0,
            msg: MsgHeader {
                t_event_ns: 3,
                ..Default::default()
            },
            ..Default::default()
        };
        let pixels: Vec<u8> = (0..64 * 32).map(|i| (i % 251) as u8).collect();
        p.publish(header, &pixels).unwrap();
        let f = s.receive().unwrap().unwrap();
        assert_eq!(f.pixels(), &pixels[..]);
        assert_eq!(f.header().msg.t_event_ns, 3);
        assert_eq!(f.header().msg.t_publish_ns, 7);
        assert_eq!(f.header().width, 64);

        assert!(matches!(
            p.publish(header, &pixels[1..]),
            Err(BusError::BadSlice { .. })
        ));
        let big = FrameHeader {
            width: 128,
            ..header
        };
        assert!(matches!(
            p.publish(big, &vec![0; 128 * 32]),
            Err(BusError::BadSlice { .. })
        ));
        let odd = FrameHeader {
            pixel_format: 0x1234,
            ..header
        };
        assert!(matches!(
            p.publish(odd, &pixels),
            Err(BusError::BadSlice { .. })
        ));
    }

    #[test]
    fn a_topic_created_with_another_payload_type_is_refused_by_name() {
        let domain = format!("t{}_type", std::process::id());
        let b = Bus::<local::Service>::open(&domain, "t", Arc::new(ManualClock::new(0))).unwrap();
        let name = ServiceName::new(VisionPoseTopic::NAME).unwrap();
        let _foreign = b
            .node
            .service_builder(&name)
            .publish_subscribe::<u64>()
            .user_header::<MsgHeader>()
            .create()
            .unwrap();
        let err = b.subscriber::<VisionPoseTopic>().err().unwrap();
        assert!(matches!(
            err,
            BusError::Service {
                topic: "vision/pose",
                ..
            }
        ));
        assert!(err.to_string().contains("vision/pose"), "{err}");
    }

    #[test]
    fn invalid_domains_are_refused() {
        for d in ["", "a/b", "with space", &"x".repeat(33)] {
            assert!(matches!(
                Bus::<local::Service>::open(d, "n", Arc::new(ManualClock::new(0))),
                Err(BusError::InvalidDomain(_))
            ));
        }
    }

    #[test]
    fn list_shows_created_topics() {
        let domain = format!("t{}_list", std::process::id());
        let b =
            Bus::<local::Service>::open(&domain, "lister", Arc::new(ManualClock::new(0))).unwrap();
        let _p = b.publisher::<ImuSampleTopic>().unwrap();
        let _f = b.frame_subscriber().unwrap();
        let names: Vec<_> = Bus::<local::Service>::list(&domain)
            .unwrap()
            .into_iter()
            .map(|t| (t.name, t.payload_type))
            .collect();
        assert!(names.contains(&("imu/sample".to_owned(), "agvloc.ImuSample".to_owned())));
        assert!(names.iter().any(|(n, _)| n == "camera/frame"));
    }
}

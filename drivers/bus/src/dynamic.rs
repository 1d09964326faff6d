//! Topics chosen by name at run time (`agvloc bus echo TOPIC`, `record`, `replay`): every topic
//! behind one interface that speaks the recorded byte form of [`crate::wire`].
//!
//! A message's recorded form is its header ([`MsgHeader`], or [`FrameHeader`] for
//! `camera/frame`) followed by its payload (for frames: the pixels).

use crate::payload::MsgHeader;
use crate::topic::*;
use crate::wire::{FieldSpec, Wire, WireError, WireField};
use crate::{Bus, BusError, Publisher, ServiceKind, SlicePublisher, SliceSubscriber, Subscriber};
use serde_json::{json, Value};

/// A message in its recorded form.
#[derive(Debug, Clone, PartialEq)]
pub struct WireMessage {
    /// Its topic.
    pub topic: &'static str,
    /// Sequence number and times (for frames: those of the frame header).
    pub header: MsgHeader,
    /// Header and payload, recorded form.
    pub bytes: Vec<u8>,
}

/// A subscriber of a topic chosen at run time.
pub trait AnySubscriber {
    /// The topic.
    fn topic(&self) -> &'static str;
    /// The oldest unread message, in recorded form.
    fn receive(&mut self) -> Result<Option<WireMessage>, BusError>;
}

/// A publisher of a topic chosen at run time.
pub trait AnyPublisher {
    /// The topic.
    fn topic(&self) -> &'static str;
    /// Publishes a message given in recorded form with its header unchanged (replay).
    fn publish_wire(&mut self, bytes: &[u8]) -> Result<(), BusError>;
    /// Subscribers connected now.
    fn subscribers(&self) -> usize;
    /// Whether the topic drops a full subscriber's oldest messages instead of waiting.
    fn overflows(&self) -> bool;
    /// Serves late joiners their history.
    fn update_connections(&self) -> Result<(), BusError>;
}

fn bad_wire(topic: &'static str, e: impl std::fmt::Display) -> BusError {
    BusError::Publish {
        topic,
        reason: format!("recorded message does not decode: {e}"),
    }
}

impl<S: ServiceKind, T: Topic> AnySubscriber for Subscriber<S, T> {
    fn topic(&self) -> &'static str {
        self.name()
    }
    fn receive(&mut self) -> Result<Option<WireMessage>, BusError> {
        let topic = self.name();
        Ok(Subscriber::receive(self)?.map(|m| {
            let mut bytes = m.header.to_wire();
            WireField::put(&m.payload, &mut bytes);
            WireMessage {
                topic,
                header: m.header,
                bytes,
            }
        }))
    }
}

impl<S: ServiceKind, T: Topic> AnyPublisher for Publisher<S, T> {
    fn topic(&self) -> &'static str {
        self.name()
    }
    fn publish_wire(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        let (header, payload) = split_fixed::<T>(bytes)?;
        self.publish_with_header(header, &payload)
    }
    fn subscribers(&self) -> usize {
        Publisher::subscribers(self)
    }
    fn overflows(&self) -> bool {
        Publisher::overflows(self)
    }
    fn update_connections(&self) -> Result<(), BusError> {
        Publisher::update_connections(self)
    }
}

/// A message of a fixed-size topic from its recorded form (an MCAP message's data, a
/// [`WireMessage`]'s bytes): its header and its payload.
pub fn decode<T: Topic>(bytes: &[u8]) -> Result<(MsgHeader, T::Payload), WireError> {
    let n = MsgHeader::WIRE_LEN.min(bytes.len());
    let header = MsgHeader::from_wire(&bytes[..n])?;
    let payload = T::Payload::from_wire(&bytes[n..])?;
    Ok((header, payload))
}

fn split_fixed<T: Topic>(bytes: &[u8]) -> Result<(MsgHeader, T::Payload), BusError> {
    decode::<T>(bytes).map_err(|e| bad_wire(T::NAME, e))
}

/// A message of a slice topic from its recorded form: its header and the slice that follows.
pub fn decode_slice<T: SliceTopic>(bytes: &[u8]) -> Result<(T::Header, &[u8]), WireError> {
    let n = <T::Header as WireField>::WIRE_LEN.min(bytes.len());
    let header = T::Header::from_wire(&bytes[..n])?;
    Ok((header, &bytes[n..]))
}

fn split_slice<T: SliceTopic>(bytes: &[u8]) -> Result<(T::Header, &[u8]), BusError> {
    decode_slice::<T>(bytes).map_err(|e| bad_wire(T::NAME, e))
}

impl<S: ServiceKind, T: SliceTopic> AnySubscriber for SliceSubscriber<S, T> {
    fn topic(&self) -> &'static str {
        self.name()
    }
    fn receive(&mut self) -> Result<Option<WireMessage>, BusError> {
        let topic = self.name();
        Ok(SliceSubscriber::receive(self)?.map(|m| {
            let mut bytes = m.header().to_wire();
            bytes.extend_from_slice(m.bytes());
            WireMessage {
                topic,
                header: *T::msg(m.header()),
                bytes,
            }
        }))
    }
}

impl<S: ServiceKind, T: SliceTopic> AnyPublisher for SlicePublisher<S, T> {
    fn topic(&self) -> &'static str {
        self.name()
    }
    fn publish_wire(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        let (header, slice) = split_slice::<T>(bytes)?;
        self.publish_with_header(header, slice).map(|_| ())
    }
    fn subscribers(&self) -> usize {
        SlicePublisher::subscribers(self)
    }
    fn overflows(&self) -> bool {
        SlicePublisher::overflows(self)
    }
    fn update_connections(&self) -> Result<(), BusError> {
        SlicePublisher::update_connections(self)
    }
}

/// Calls `$body` with `$T` bound to the marker type of the slice topic called `$name`, or
/// evaluates `$else`.
macro_rules! with_slice_topic {
    ($name:expr, $T:ident => $body:expr, _ => $else:expr) => {
        match $name {
            CameraFrameTopic::NAME => { type $T = CameraFrameTopic; $body }
            LogTopic::NAME => { type $T = LogTopic; $body }
            _ => with_raw_topic!($name, $T => $body, _ => $else),
        }
    };
}

/// [`with_slice_topic`] for the `raw/*` topics alone.
macro_rules! with_raw_topic {
    ($name:expr, $T:ident => $body:expr, _ => $else:expr) => {
        match $name {
            RawPlatformTopic::NAME => {
                type $T = RawPlatformTopic;
                $body
            }
            RawImuTopic::NAME => {
                type $T = RawImuTopic;
                $body
            }
            RawPlcTopic::NAME => {
                type $T = RawPlcTopic;
                $body
            }
            _ => $else,
        }
    };
}

/// Calls `$body` with `$T` bound to the marker type of the fixed topic called `$name`, or
/// evaluates `$else` when no fixed topic has that name.
macro_rules! with_fixed_topic {
    ($name:expr, $T:ident => $body:expr, _ => $else:expr) => {
        match $name {
            PlatformStateTopic::NAME => {
                type $T = PlatformStateTopic;
                $body
            }
            ImuSampleTopic::NAME => {
                type $T = ImuSampleTopic;
                $body
            }
            PlcWheelsTopic::NAME => {
                type $T = PlcWheelsTopic;
                $body
            }
            OdometryTwistTopic::NAME => {
                type $T = OdometryTwistTopic;
                $body
            }
            VisionBlobsTopic::NAME => {
                type $T = VisionBlobsTopic;
                $body
            }
            VisionPoseTopic::NAME => {
                type $T = VisionPoseTopic;
                $body
            }
            FusionPoseTopic::NAME => {
                type $T = FusionPoseTopic;
                $body
            }
            HealthTopic::NAME => {
                type $T = HealthTopic;
                $body
            }
            GatewayCommandTopic::NAME => {
                type $T = GatewayCommandTopic;
                $body
            }
            _ => $else,
        }
    };
}

fn unknown(topic: &str) -> BusError {
    BusError::UnknownTopic {
        topic: topic.to_owned(),
        known: all_topics().collect::<Vec<_>>().join(", "),
    }
}

/// The canonical `&'static` name of a topic, or an error listing the known ones.
pub fn topic_name(topic: &str) -> Result<&'static str, BusError> {
    all_topics()
        .find(|t| *t == topic)
        .ok_or_else(|| unknown(topic))
}

/// A subscriber of `topic` (a back chain topic too: `back/platform/state`).
pub fn subscriber<S: ServiceKind + 'static>(
    bus: &Bus<S>,
    topic: &str,
) -> Result<Box<dyn AnySubscriber>, BusError> {
    let at = topic_name(topic)?;
    with_slice_topic!(base_topic(at), T => return Ok(Box::new(bus.slice_subscriber_at::<T>(at)?)), _ => ());
    with_fixed_topic!(base_topic(at), T => Ok(Box::new(bus.subscriber_at::<T>(at)?)), _ => Err(unknown(topic)))
}

/// A publisher of `topic` with `delivery`; slices (frames, raw chunks) of at most
/// `max_slice_bytes`, or the topic's default capacity when `None`.
pub fn publisher<S: ServiceKind + 'static>(
    bus: &Bus<S>,
    topic: &str,
    max_slice_bytes: Option<usize>,
    delivery: crate::Delivery,
) -> Result<Box<dyn AnyPublisher>, BusError> {
    let at = topic_name(topic)?;
    with_slice_topic!(base_topic(at), T => {
        let max = max_slice_bytes.unwrap_or(T::DEFAULT_MAX_BYTES);
        return Ok(Box::new(bus.slice_publisher_at::<T>(at, max, delivery, 2)?));
    }, _ => ());
    with_fixed_topic!(base_topic(at), T => Ok(Box::new(bus.publisher_at::<T>(at, delivery)?)), _ => Err(unknown(topic)))
}

fn schema_doc(
    type_name: &str,
    header: Vec<FieldSpec>,
    header_fmt: String,
    payload: Value,
) -> Value {
    json!({
        "encoding": WIRE_ENCODING,
        "byte_order": "little",
        "type_name": type_name,
        "header": header,
        "header_struct_format": header_fmt,
        "payload": payload,
    })
}

/// The encoding name of agvloc's recorded form, in schemas and channels.
pub const WIRE_ENCODING: &str = "agvloc.wire.v1";

/// The schema name of `topic` in recordings: the payload type, or for a slice topic its
/// header type.
pub fn schema_name(topic: &str) -> Result<&'static str, BusError> {
    let topic = base_topic(topic);
    with_slice_topic!(topic, T => return Ok(<T as SliceTopic>::Header::TYPE_NAME), _ => ());
    with_fixed_topic!(topic, T => Ok(<T as Topic>::Payload::TYPE_NAME), _ => Err(unknown(topic)))
}

/// The schema of `topic`'s recorded form, as JSON (stored in recordings; `docs/recording.md`).
pub fn schema_json(topic: &str) -> Result<Value, BusError> {
    let topic = base_topic(topic);
    with_slice_topic!(topic, T => {
        let rest = if topic == CameraFrameTopic::NAME {
            "pixels: u8, rows packed, width*height*bytes_per_pixel(pixel_format) bytes"
        } else if topic == LogTopic::NAME {
            "text: UTF-8, at most 1024 bytes"
        } else {
            "the bytes as they crossed the link"
        };
        return Ok(schema_doc(
            <T as SliceTopic>::Header::TYPE_NAME,
            <T as SliceTopic>::Header::fields(),
            <T as SliceTopic>::Header::struct_format(),
            json!({"slice": rest}),
        ));
    }, _ => ());
    with_fixed_topic!(topic, T => Ok(schema_doc(
        <T as Topic>::Payload::TYPE_NAME,
        MsgHeader::fields(),
        MsgHeader::struct_format(),
        json!({
            "fields": <T as Topic>::Payload::fields(),
            "struct_format": <T as Topic>::Payload::struct_format(),
        }),
    )), _ => Err(unknown(topic)))
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// A recorded message as JSON: `{"header": {...}, "payload": {...}}`. A frame's payload is a
/// summary of its pixels (count, maximum, mean); a raw chunk's is its bytes in hex (the first
/// 256).
pub fn to_json(topic: &str, bytes: &[u8]) -> Result<Value, BusError> {
    let topic = base_topic(topic_name(topic)?);
    if topic == CameraFrameTopic::NAME {
        let (h, pixels) = split_slice::<CameraFrameTopic>(bytes)?;
        let max = pixels.iter().copied().max().unwrap_or(0);
        let mean = if pixels.is_empty() {
            0.0
        } else {
            pixels.iter().map(|&p| f64::from(p)).sum::<f64>() / pixels.len() as f64
        };
        return Ok(json!({
            "header": h.msg,
            "payload": {
                "width": h.width, "height": h.height,
                "pixel_format": h.pixel_format, "exposure_us": h.exposure_us,
                "gain_db": h.gain_db, "camera_frame_id": h.camera_frame_id,
                "offset_x_px": h.offset_x_px, "offset_y_px": h.offset_y_px,
                "pixel_bytes": pixels.len(), "max_byte": max, "mean_byte": mean,
            },
        }));
    }
    if topic == LogTopic::NAME {
        let (h, text) = split_slice::<LogTopic>(bytes)?;
        return Ok(json!({
            "header": h.msg,
            "payload": {
                "level": crate::payload::log_level_name(h.level).unwrap_or("unknown"),
                "node": h.node_name(),
                "dropped_before": h.dropped_before,
                "text": String::from_utf8_lossy(text),
            },
        }));
    }
    with_raw_topic!(topic, T => {
        let (h, raw) = split_slice::<T>(bytes)?;
        return Ok(json!({
            "header": h.msg,
            "payload": {
                "direction": if h.direction == crate::payload::DIRECTION_TX { "tx" } else { "rx" },
                "link": h.link,
                "bytes": raw.len(),
                "hex": hex(&raw[..raw.len().min(256)]),
            },
        }));
    }, _ => ());
    with_fixed_topic!(topic, T => {
        let (header, payload) = split_fixed::<T>(bytes)?;
        Ok(json!({"header": header, "payload": payload}))
    }, _ => Err(unknown(topic)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use crate::payload::*;
    use crate::wire::WireField;
    use std::sync::Arc;

    #[test]
    fn header_sizes_match_their_recorded_form() {
        assert_eq!(MsgHeader::default().to_wire().len(), MsgHeader::WIRE_LEN);
        assert_eq!(MsgHeader::WIRE_LEN, 24);
        assert_eq!(
            FrameHeader::default().to_wire().len(),
            FrameHeader::WIRE_LEN
        );
        assert_eq!(FrameHeader::WIRE_LEN, 56);
        assert_eq!(RawHeader::default().to_wire().len(), RawHeader::WIRE_LEN);
        assert_eq!(LogHeader::default().to_wire().len(), LogHeader::WIRE_LEN);
        assert_eq!(LogHeader::WIRE_LEN, 64, "docs/recording.md");
        assert_eq!(
            VisionBlobs::default().to_wire().len(),
            VisionBlobs::WIRE_LEN
        );
    }

    #[test]
    fn every_topic_has_a_schema_and_a_name() {
        for t in all_topics() {
            let s = schema_json(t).unwrap();
            assert_eq!(s["encoding"], "agvloc.wire.v1");
            assert_eq!(s["type_name"], schema_name(t).unwrap());
        }
        assert!(matches!(
            schema_json("no/such"),
            Err(BusError::UnknownTopic { .. })
        ));
    }

    #[test]
    fn wire_publish_and_receive_keep_headers_and_bytes() {
        let domain = format!("t{}_dyn", std::process::id());
        let bus = Bus::<crate::local::Service>::open(&domain, "dyn", Arc::new(ManualClock::new(9)))
            .unwrap();
        for topic in all_topics() {
            let mut sub = subscriber(&bus, topic).unwrap();
            let mut publ = publisher(&bus, topic, Some(64), crate::Delivery::Live).unwrap();
            let header = MsgHeader {
                seq: 41,
                t_event_ns: 5,
                t_publish_ns: 6,
            };
            let base = base_topic(topic);
            assert_eq!(sub.topic(), topic);
            assert_eq!(publ.topic(), topic);
            let bytes = if RAW_TOPICS.contains(&base) {
                let rh = RawHeader {
                    msg: header,
                    direction: DIRECTION_TX,
                    link: 3,
                };
                let mut b = rh.to_wire();
                b.extend([0xFFu8, 0x01, 0x00, 0x51, 0x00, 0x00, 0x52]);
                b
            } else if base == LogTopic::NAME {
                let lh = LogHeader {
                    msg: header,
                    level: LOG_WARN,
                    dropped_before: 2,
                    node: name_field("plc"),
                };
                let mut b = lh.to_wire();
                b.extend(b"agvloc_plc: PLC silent for 1 s");
                b
            } else if base == CameraFrameTopic::NAME {
                let fh = FrameHeader {
                    msg: header,
                    width: 4,
                    height: 4,
                    pixel_format: PIXEL_FORMAT_MONO8,
                    ..Default::default()
                };
                let mut b = fh.to_wire();
                b.extend(0u8..16);
                b
            } else {
                let mut b = header.to_wire();
                with_fixed_topic!(base, T => {
                    <T as Topic>::Payload::default().put(&mut b)
                }, _ => unreachable!());
                b
            };
            publ.publish_wire(&bytes).unwrap();
            let got = sub.receive().unwrap().unwrap();
            assert_eq!(got.bytes, bytes, "{topic}");
            assert_eq!(got.header, header, "{topic}");
            let j = to_json(topic, &got.bytes).unwrap();
            assert_eq!(j["header"]["seq"], 41);
            if topic == LogTopic::NAME {
                assert_eq!(j["payload"]["node"], "plc");
                assert_eq!(j["payload"]["level"], "warn");
                assert_eq!(j["payload"]["text"], "agvloc_plc: PLC silent for 1 s");
                let mut unknown_level = bytes.clone();
                unknown_level[24..28].copy_from_slice(&9u32.to_le_bytes());
                assert!(publ.publish_wire(&unknown_level).is_err());
            } else if !RAW_TOPICS.contains(&base) {
                // A raw chunk may have any length; every other form has exactly one.
                assert!(
                    publ.publish_wire(&bytes[..bytes.len() - 1]).is_err(),
                    "{topic}"
                );
            }
        }
    }
}

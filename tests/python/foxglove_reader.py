#!/usr/bin/env python3
"""An independent reader of what agvloc gives Foxglove, knowing nothing of agvloc's code: it
decodes with Foxglove's published schemas (`foxglove-schemas-protobuf`) and the JSON channels'
own JSON Schemas.

    foxglove_reader.py ws ws://127.0.0.1:8765 --seconds 5 [--topic /fusion/pose ...] [--stall]
    foxglove_reader.py mcap OUT.mcap

`ws` speaks the Foxglove WebSocket protocol with the `websockets` package (subprotocol
`foxglove.sdk.v1`, the name the Foxglove SDK gives it; the older `foxglove.websocket.v1` is
offered too), subscribes to the given topics (default: every advertised channel) and listens
for --seconds; with --stall it subscribes and then reads nothing (a client that hangs).
`mcap` reads a file with the PyPI `mcap` reader.

Both print one JSON object: the channels (topic -> encoding, schema name), and per topic the
number of messages and their decoded contents (protobuf as dicts via json_format, JSON as
parsed). Messages that do not decode, numbers that are not finite, and JSON fields that are
not in their schema or not of its type are counted under `undecodable`, `non_finite` and
`off_schema`.
"""

import argparse
import asyncio
import base64
import importlib
import json
import math
import struct
import sys
import time

import websockets


def to_dict(m):
    """A protobuf message as plain JSON values, every field present: times as integer
    nanoseconds, bytes as their length and first bytes, non-finite numbers as strings."""
    name = m.DESCRIPTOR.full_name
    if name == "google.protobuf.Timestamp":
        return m.seconds * 1_000_000_000 + m.nanos
    if name == "google.protobuf.Duration":
        return m.seconds * 1_000_000_000 + m.nanos
    out = {}
    for f in m.DESCRIPTOR.fields:
        v = getattr(m, f.name)
        repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED

        def one(x):
            if f.type == f.TYPE_MESSAGE:
                return to_dict(x)
            if f.type == f.TYPE_BYTES:
                return {"len": len(x), "head": x[:4].hex()}
            if isinstance(x, float) and not math.isfinite(x):
                return "NaN" if x != x else ("Infinity" if x > 0 else "-Infinity")
            return x

        if repeated:
            out[f.name] = [one(x) for x in v]
        elif f.type == f.TYPE_MESSAGE and not m.HasField(f.name):
            out[f.name] = None
        else:
            out[f.name] = one(v)
    return out


def non_finite(value):
    """Numbers in a decoded message that are not finite (json_format writes them as strings)."""
    if isinstance(value, dict):
        return sum(non_finite(v) for v in value.values())
    if isinstance(value, list):
        return sum(non_finite(v) for v in value)
    if isinstance(value, float):
        return 0 if math.isfinite(value) else 1
    if value in ("NaN", "Infinity", "-Infinity"):
        return 1
    return 0


JSON_TYPES = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,),
              "object": (dict,), "null": (type(None),)}


def off_schema(value, schema):
    """Fields of a JSON message its JSON Schema does not declare, or of another type."""
    props = schema.get("properties", {})
    bad = 0
    for k, v in value.items():
        if k not in props:
            bad += 1
            continue
        types = props[k].get("type", [])
        types = [types] if isinstance(types, str) else types
        ok = any(isinstance(v, JSON_TYPES[t]) and not (t in ("number", "integer") and isinstance(v, bool))
                 for t in types)
        bad += 0 if ok else 1
    return bad


def decoder(schema_name, encoding, schema_data=b""):
    if encoding == "protobuf":
        # foxglove.PoseInFrame -> foxglove_schemas_protobuf.PoseInFrame_pb2.PoseInFrame
        name = schema_name.split(".")[-1]
        module = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
        cls = getattr(module, name)

        def decode(data):
            m = cls()
            m.ParseFromString(data)
            return to_dict(m)

        return decode
    if encoding == "json":
        schema = json.loads(schema_data) if schema_data else {}

        def decode_json(data):
            v = json.loads(data.decode("utf-8"))
            decode_json.off_schema += off_schema(v, schema)
            return v

        decode_json.off_schema = 0
        return decode_json
    raise ValueError(f"unknown message encoding {encoding}")


class Tally:
    """Per-topic counts and decoded contents."""

    def __init__(self, keep):
        self.keep = keep
        self.out = {"channels": {}, "messages": {}, "undecodable": {}, "non_finite": {},
                    "off_schema": {}, "server": None}
        self.decoders = {}

    def channel(self, key, topic, encoding, schema_name, schema_data):
        self.out["channels"][topic] = {"encoding": encoding, "schemaName": schema_name}
        self.decoders[key] = (topic, decoder(schema_name, encoding, schema_data))

    def message(self, key, log_time, data):
        topic, decode = self.decoders[key]
        entry = self.out["messages"].setdefault(topic, {"count": 0, "bytes": 0, "items": []})
        entry["count"] += 1
        entry["bytes"] += len(data)
        try:
            value = decode(bytes(data))
        except Exception as e:  # noqa: BLE001 - any failure to decode is what is counted
            n = self.out["undecodable"].get(topic, 0)
            if n == 0:
                print(f"{topic}: {e}", file=sys.stderr)
            self.out["undecodable"][topic] = n + 1
            return
        n = non_finite(value)
        if n:
            self.out["non_finite"][topic] = self.out["non_finite"].get(topic, 0) + n
        if len(entry["items"]) < self.keep:
            entry["items"].append({"log_time_ns": log_time, "value": value})

    def result(self):
        for topic, decode in self.decoders.values():
            bad = getattr(decode, "off_schema", 0)
            if bad:
                self.out["off_schema"][topic] = bad
        return self.out


async def listen(url, seconds, topics, tally, stall):
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                  max_size=None, max_queue=4) as ws:
        end = time.monotonic() + seconds
        next_sub = 1
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.05, end - time.monotonic()))
            except asyncio.TimeoutError:
                break
            except websockets.ConnectionClosed:
                # The server went away (it was stopped): what came until then is the result.
                tally.out["closed_by_server"] = True
                break
            if isinstance(msg, str):
                j = json.loads(msg)
                if j.get("op") == "serverInfo":
                    tally.out["server"] = j.get("name")
                elif j.get("op") == "advertise":
                    want = []
                    for c in j["channels"]:
                        if topics and c["topic"] not in topics:
                            continue
                        schema = c.get("schema", "")
                        data = base64.b64decode(schema) if c.get("schemaEncoding") == "protobuf" else schema.encode()
                        tally.channel(next_sub, c["topic"], c["encoding"], c["schemaName"], data)
                        want.append({"id": next_sub, "channelId": c["id"]})
                        next_sub += 1
                    if want:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": want}))
                        if stall:
                            # Subscribed, and never reads again: the server's queue for this
                            # client fills while the socket's buffers do.
                            await asyncio.sleep(max(0.0, end - time.monotonic()))
                            return
                continue
            # Binary: opcode 1 = message data: u32 subscription id, u64 log time, payload.
            if msg[0] != 1:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
            if sub_id in tally.decoders:
                tally.message(sub_id, log_time, msg[13:])


def read_mcap(path, tally):
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if channel.id not in tally.decoders:
                tally.channel(channel.id, channel.topic, channel.message_encoding,
                              schema.name if schema else "", schema.data if schema else b"")
            tally.message(channel.id, message.log_time, message.data)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="mode", required=True)
    w = sub.add_parser("ws")
    w.add_argument("url")
    w.add_argument("--seconds", type=float, default=5.0)
    w.add_argument("--topic", action="append", default=[])
    w.add_argument("--stall", action="store_true")
    m = sub.add_parser("mcap")
    m.add_argument("file")
    for x in (w, m):
        x.add_argument("--keep", type=int, default=100000, help="decoded messages kept per topic")
    a = p.parse_args()
    tally = Tally(a.keep)
    if a.mode == "ws":
        asyncio.run(listen(a.url, a.seconds, set(a.topic), tally, a.stall))
    else:
        read_mcap(a.file, tally)
    print(json.dumps(tally.result()))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Reads an agvloc recording with the `mcap` Python package and nothing of agvloc's code.

Each channel's schema (encoding agvloc.wire.v1) carries the Python `struct` formats of the
message header and payload, so every fixed-size message is decoded from the file alone. Prints
one JSON object: per topic, the decoded messages (header and payload fields; slices as their
length and first bytes).

    python3 tests/python/read_recording.py recording.mcap
"""
import json
import struct
import sys

from mcap.reader import make_reader


def flat_names(fields):
    """Field names in struct order, arrays and nested types expanded."""
    names = []
    for f in fields:
        count = f.get("count")
        inner = f.get("fields")
        if inner:
            one = flat_names(inner)
            for i in range(count or 1):
                prefix = f"{f['name']}[{i}]." if count else f"{f['name']}."
                names += [prefix + n for n in one]
        elif count:
            names += [f"{f['name']}[{i}]" for i in range(count)]
        else:
            names.append(f["name"])
    return names


def decode(schema, data):
    hfmt = schema["header_struct_format"]
    hlen = struct.calcsize(hfmt)
    header = dict(zip(flat_names(schema["header"]), struct.unpack(hfmt, data[:hlen])))
    payload = schema["payload"]
    if "struct_format" in payload:
        values = struct.unpack(payload["struct_format"], data[hlen:])
        body = dict(zip(flat_names(payload["fields"]), values))
    else:
        rest = data[hlen:]
        body = {"slice_bytes": len(rest), "first_bytes": list(rest[:8])}
    return {"header": header, "payload": body}


def main(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "agvloc.wire.v1", schema.encoding
            doc = json.loads(schema.data)
            m = decode(doc, message.data)
            m["log_time"] = message.log_time
            out.setdefault(channel.topic, []).append(m)
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1])

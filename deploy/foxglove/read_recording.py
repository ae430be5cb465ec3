#!/usr/bin/env python3
"""Reads a Telefield recording with the official MCAP reader (PyPI `mcap`), not our writer's
own code, and decodes every message of every channel with the schema the file itself
carries: protobuf channels through `mcap-protobuf-support`, which builds each message
class from the FileDescriptorSet stored in the file; JSON channels with `json`.

Prints one JSON object: per topic, its schema, its encoding, how many messages decoded,
and a few fields of the first one. Exits 1 if any message does not decode, if a
Foxglove topic is missing, or if a Foxglove topic's schema is not Foxglove's.

    python3 deploy/foxglove/read_recording.py FILE.mcap [--require TOPIC ...]
"""

import argparse
import json
import sys

from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from google.protobuf.json_format import MessageToDict


class JsonDecoderFactory(McapDecoderFactory):
    """The `telefield.*` records: JSON with a JSON schema."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


def summary_of(decoded):
    if isinstance(decoded, dict):
        return sorted(decoded.keys())[:8]
    as_dict = MessageToDict(decoded, preserving_proto_field_name=True)
    return sorted(as_dict.keys())[:8]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("file")
    parser.add_argument("--require", action="append", default=[], help="a topic that must hold messages")
    args = parser.parse_args()
    topics = {}
    failures = []
    with open(args.file, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoderFactory(), JsonDecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            entry = topics.setdefault(
                channel.topic,
                {
                    "schema": schema.name if schema else None,
                    "schema_encoding": schema.encoding if schema else None,
                    "message_encoding": channel.message_encoding,
                    "messages": 0,
                },
            )
            if entry["messages"] == 0:
                entry["first"] = summary_of(decoded)
                if channel.message_encoding == "protobuf":
                    # The class was built from the file's own descriptor: its full name is the schema's.
                    full_name = decoded.DESCRIPTOR.full_name
                    if full_name != schema.name:
                        failures.append(f"{channel.topic}: decoded as {full_name}, schema says {schema.name}")
            entry["messages"] += 1
    for topic in args.require:
        if topics.get(topic, {}).get("messages", 0) == 0:
            failures.append(f"{topic}: no messages")
    for topic, entry in topics.items():
        if entry["message_encoding"] == "protobuf" and not (entry["schema"] or "").startswith("foxglove."):
            failures.append(f"{topic}: schema {entry['schema']} is not one of Foxglove's")
    print(json.dumps({"topics": topics, "failures": failures}, indent=1))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

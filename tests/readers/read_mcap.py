"""Reads an MCAP file with the PyPI `mcap` package (a reader no one here
wrote) and prints a JSON summary: per topic the message count, schema name,
schema and message encodings; whether log times are in order; the metadata;
the last /vehicles message, decoded; and how /scene drew the links (how
many scenes had a links entity of one line, or of two: solid and dashed,
and the most points the dashed one had)."""

import json
import sys

from mcap.reader import make_reader


def main(path):
    topics = {}
    schemas = {}
    last_time = 0
    in_order = True
    last_vehicles = None
    event_kinds = []
    vehicle_ticks = []
    bad_json = 0
    link_lines = {}
    dashed_points = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            t = topics.setdefault(
                channel.topic,
                {
                    "count": 0,
                    "schema": schema.name if schema else None,
                    "schema_encoding": schema.encoding if schema else None,
                    "message_encoding": channel.message_encoding,
                },
            )
            t["count"] += 1
            if schema:
                schemas[channel.topic] = json.loads(schema.data)
            if message.log_time < last_time:
                in_order = False
            last_time = message.log_time
            try:
                decoded = json.loads(message.data)
            except ValueError:
                bad_json += 1
                continue
            if channel.topic == "/vehicles":
                last_vehicles = decoded
                vehicle_ticks.append(decoded.get("tick"))
            if channel.topic == "/events":
                event_kinds.append(decoded.get("kind"))
            if channel.topic == "/scene":
                for e in decoded.get("entities", []):
                    if e.get("id") == "links":
                        lines = e.get("lines", [])
                        link_lines[str(len(lines))] = link_lines.get(str(len(lines)), 0) + 1
                        if len(lines) == 2:
                            dashed_points = max(dashed_points, len(lines[1]["points"]))
        f.seek(0)
        reader = make_reader(f)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        summary = reader.get_summary()
        stats = summary.statistics if summary else None
        chunks = summary.chunk_indexes if summary else []
        # What a player needs to seek: every chunk holds messages, with a
        # message index per channel in it, and true start and end times.
        empty_chunks = sum(1 for c in chunks if not c.message_index_offsets)
        first_time = min((c.message_start_time for c in chunks), default=None)
    print(
        json.dumps(
            {
                "topics": topics,
                "schemas": schemas,
                "in_order": in_order,
                "bad_json": bad_json,
                "metadata": metadata,
                "message_count": stats.message_count if stats else None,
                "chunks": len(chunks),
                "compression": sorted({c.compression for c in chunks}),
                "chunks_without_message_indexes": empty_chunks,
                "first_chunk_start_ns": first_time,
                "start_ns": stats.message_start_time if stats else None,
                "last_vehicles": last_vehicles,
                "event_kinds": event_kinds,
                "vehicle_ticks": vehicle_ticks,
                "link_lines": link_lines,
                "dashed_points": dashed_points,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])

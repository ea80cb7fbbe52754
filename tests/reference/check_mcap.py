"""Opens an `aligndrive record` MCAP file with the PyPI `mcap` reader and checks it.

    check_mcap.py FILE [--expect-features]

Checks the channels (one per recorded topic, the frame scene and the Foxglove scene), their
schemas (the contract description: header fields, tensor layout with its id; the JSON
schemas), the message counts against the recorder's counters, and decodes one message per
channel: a raw message's header by the schema's field table and its tensors by the layout
(numpy), a JSON message by its schema's required keys. Prints one line per channel; exits
non-zero on the first problem.
"""
import json
import sys

import numpy as np
from mcap.reader import make_reader

RAW = "aligndrive-header+payload"


def fail(msg):
    print(f"check_mcap: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def header_field(fields, buf, name):
    for f in fields:
        if f["name"] == name:
            return np.frombuffer(buf, dtype=f["type"], count=f["count"], offset=f["offset"])
    fail(f"header field {name} not in the schema")


def main():
    path = sys.argv[1]
    expect_features = "--expect-features" in sys.argv
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if summary is None:
            fail("no summary section")
        counts = summary.statistics.channel_message_counts
        channels = {c.topic: c for c in summary.channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    recorder = {k: dict(kv.split("=") for kv in v.split()) for k, v in meta["aligndrive.counts"].items()
                if k not in ("part", "complete")}
    want = {"/sensor/frame", "/drive_path/paths", "/longitudinal/plan", "/control/command",
            "/vehicle/state", "/aligndrive/frame_scene", "/scene"}
    if expect_features:
        want.add("/perception/features")
    missing = want - set(channels)
    if missing:
        fail(f"channels missing: {sorted(missing)} (have {sorted(channels)})")
    if "toml" not in meta.get("aligndrive.config", {}):
        fail("no aligndrive.config metadata with the configuration")
    seen = set()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if channel.topic in seen:
                continue
            seen.add(channel.topic)
            key = channel.metadata["aligndrive.topic"]
            n = counts[channel.id]
            if int(recorder[key]["written"]) != n:
                fail(f"{channel.topic}: {n} messages, the recorder wrote {recorder[key]['written']}")
            if channel.message_encoding == RAW:
                doc = json.loads(schema.data)
                hdr = doc["header"]
                hb = hdr["bytes"]
                buf = message.data
                if len(buf) < hb:
                    fail(f"{channel.topic}: message shorter than its header")
                frame = int(header_field(hdr["fields"], buf, "frame_id")[0])
                pub = int(header_field(hdr["fields"], buf, "publish_time_ns")[0])
                if message.log_time != pub:
                    fail(f"{channel.topic}: log time {message.log_time} is not the header's publish time {pub}")
                learn = int(header_field(hdr["fields"], buf, "learn")[0])
                if learn not in (0, 1):
                    fail(f"{channel.topic}: header learn {learn} is neither 0 nor 1")
                payload = buf[hb:]
                p = doc["payload"]
                if p["kind"] == "tensors":
                    layout_id = int(header_field(hdr["fields"], buf, "layout_id")[0])
                    if layout_id != int(p["layout_id"], 16):
                        fail(f"{channel.topic}: header layout id {layout_id:#x} != schema {p['layout_id']}")
                    if len(payload) != 4 * p["words"]:
                        fail(f"{channel.topic}: {len(payload)} payload bytes, the layout has {p['words']} words")
                    words = np.frombuffer(payload, dtype="<f4")
                    t = next(t for t in p["tensors"] if t["dtype"] == "f32")
                    x = words[t["offset_words"]:t["offset_words"] + t["len_words"]].reshape(t["shape"])
                    desc = f"{t['name']} {list(x.shape)} finite={bool(np.isfinite(x).all())}"
                else:
                    if len(payload) != p["bytes"]:
                        fail(f"{channel.topic}: {len(payload)} bytes, the struct has {p['bytes']}")
                    f0 = p["fields"][0]
                    v = np.frombuffer(payload, dtype=f0["type"], count=f0["count"], offset=f0["offset"])
                    desc = f"{p['type']}.{f0['name']}={v[0]:.3f}"
                print(f"{channel.topic:<26} {n:>5} msgs  {schema.name:<34} frame {frame:<4} {desc}")
            else:
                if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                    fail(f"{channel.topic}: encoding {schema.encoding}/{channel.message_encoding}")
                doc = json.loads(message.data)
                sch = json.loads(schema.data)
                if channel.topic == "/scene":
                    if schema.name != "foxglove.SceneUpdate":
                        fail(f"/scene schema is {schema.name}")
                    ids = [e["id"] for e in doc["entities"]]
                    for want_id in ("agents", "map", "drive_paths", "plan", "ego"):
                        if want_id not in ids:
                            fail(f"/scene: no {want_id} entity")
                    paths = next(e for e in doc["entities"] if e["id"] == "drive_paths")["lines"]
                    desc = f"entities {ids}, {len(paths)} drive paths"
                else:
                    for k in sch.get("required", []):
                        if k not in doc:
                            fail(f"{channel.topic}: no `{k}`")
                    desc = f"frame {doc['frame_id']} path {doc['chosen_path']} candidate {doc['candidate']}"
                print(f"{channel.topic:<26} {n:>5} msgs  {schema.name:<34} {desc}")
    if seen != set(channels):
        fail(f"channels without messages: {sorted(set(channels) - seen)}")
    print(f"check_mcap: ok ({len(seen)} channels)")


if __name__ == "__main__":
    main()

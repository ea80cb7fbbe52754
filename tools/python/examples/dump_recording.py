#!/usr/bin/env python3
"""Decodes an MCAP recording with aligndrive_client and prints every message of the chosen
topics as one JSON object per line (header scalars, and every tensor or struct field as
nested lists), for comparison with the Rust reader (services/tests/pyclient.rs).

    PYTHONPATH=tools/python python tools/python/examples/dump_recording.py run.mcap \
        --contract contract.json --topic longitudinal/plan --topic control/command
"""

import argparse
import json
import sys

import numpy as np

from aligndrive_client import Contract, recording


def plain(v):
    """A JSON value of a decoded field or tensor."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording")
    ap.add_argument("--contract", required=True, help="a document from `aligndrive contracts --out FILE`")
    ap.add_argument("--topic", action="append", required=True, help="topic key (repeatable)")
    a = ap.parse_args()
    contract = Contract.load(a.contract)
    n = 0
    for m in recording.messages(a.recording, contract, topics=set(a.topic)):
        header = {k: v for k, v in m.header.items() if not isinstance(v, np.ndarray)}
        values = m.tensors if m.topic.kind == "tensors" else m.fields
        print(json.dumps({"topic": m.topic.key, "header": header, "values": {k: plain(v) for k, v in values.items()}}))
        n += 1
    print(f"decoded {n} messages", file=sys.stderr)
    return 0 if n else 1


if __name__ == "__main__":
    sys.exit(main())

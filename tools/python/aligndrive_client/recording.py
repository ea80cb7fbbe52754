"""Reading an MCAP recording (`aligndrive run --record`, `aligndrive record`) with the same
decoder as the live client. Needs the PyPI `mcap` reader (`pip install aligndrive-client[mcap]`).

Each raw channel carries its contract as its schema (the same JSON the contract document has
per topic, without the transport part); the reader refuses a channel whose schema differs
from the contract, so a recording is never decoded with another layout.
"""

from __future__ import annotations

import json
from typing import Iterator, Optional, Set

from .contract import Contract, ContractError
from .message import Message, decode

RAW_ENCODING = "aligndrive-header+payload"


def messages(path: str, contract: Contract, topics: Optional[Set[str]] = None, identity: bool = True) -> Iterator[Message]:
    """The raw messages of the recording at `path`, in file order, decoded (copies); only
    `topics` (keys such as `longitudinal/plan`) when given."""
    try:
        from mcap.reader import make_reader
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ContractError(f"reading MCAP needs the PyPI `mcap` package ({e}): pip install mcap==1.6.0") from None
    checked: Set[str] = set()
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            if channel.message_encoding != RAW_ENCODING:
                continue
            key = channel.topic.lstrip("/")
            if topics is not None and key not in topics:
                continue
            if key not in checked:
                want = {k: v for k, v in contract.topic(key).doc().items() if k != "ipc"}
                got = json.loads(schema.data)
                if got != want:
                    raise ContractError(
                        f"{path}: channel {channel.topic} was recorded with another contract than the "
                        "document's (generate it with the recording's configuration and build)"
                    )
                checked.add(key)
            yield decode(contract, key, message.data, copy=True, identity=identity)

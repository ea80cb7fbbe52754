"""The pipeline's contract, read from the document `aligndrive contracts --json` prints.

Nothing about a message's layout is written down here: header fields (name, byte offset,
type, count), tensor layouts (name, dtype, shape, offset in 4-byte words), fixed structs,
service names, iceoryx2 type details, the iceoryx2 configuration and the pipeline identity
all come from the Rust side (`aligndrive_record::schema::contract_json`, the same schema the
MCAP recorder writes per channel). A field added to a Rust message shows up here unchanged.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

if sys.byteorder != "little":  # pragma: no cover - every target of the runtime is little-endian
    raise ImportError("aligndrive_client reads little-endian shared memory; this host is big-endian")

# Field types of the contract document (numpy's little-endian names) and their ctypes.
_CTYPES = {
    "<u4": ctypes.c_uint32,
    "<u8": ctypes.c_uint64,
    "<f4": ctypes.c_float,
    "<f8": ctypes.c_double,
}
_TENSOR_DTYPES = {"f32": np.dtype("<f4"), "u8": np.dtype("u1")}
# The ctypes element of a slice payload, by its iceoryx2 type name.
_SLICE_ELEMENTS = {"f32": ctypes.c_float}


class ContractError(Exception):
    """A message, a service or the document itself disagrees with the contract."""


def _field_dtype(fields: Sequence[dict], nested: Optional[np.dtype], size: int) -> np.dtype:
    names, formats, offsets = [], [], []
    for f in fields:
        base = nested if f["type"] == "TensorDesc" else np.dtype(f["type"])
        if base is None:
            raise ContractError(f"field `{f['name']}` has type {f['type']} without a table")
        names.append(f["name"])
        formats.append((base, (f["count"],)) if f["count"] != 1 or f["type"] == "TensorDesc" else base)
        offsets.append(f["offset"])
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size})


def _ctype(name: str, fields: Sequence[dict], nested: Optional[type], type_name: Optional[str]) -> type:
    """A ctypes structure with the table's fields (its size and alignment are what iceoryx2
    compares) and, for a top-level message, the Rust `#[type_name]`."""
    cfields = []
    for f in fields:
        base = nested if f["type"] == "TensorDesc" else _CTYPES.get(f["type"])
        if base is None:
            raise ContractError(f"field `{f['name']}` has unknown type {f['type']}")
        cfields.append((f["name"], base * f["count"] if f["count"] != 1 or f["type"] == "TensorDesc" else base))
    body: Dict[str, Any] = {"_fields_": cfields}
    if type_name is not None:
        body["type_name"] = staticmethod(lambda: type_name)
    cls = type(name, (ctypes.Structure,), body)
    for f in fields:
        got = getattr(cls, f["name"]).offset
        if got != f["offset"]:
            raise ContractError(
                f"{name}.{f['name']}: the C layout puts it at byte {got}, the contract at {f['offset']}"
            )
    return cls


@dataclass(frozen=True)
class TensorSpec:
    """One named tensor of a payload (offsets and lengths in 4-byte words)."""

    name: str
    dtype: np.dtype
    dtype_code: int
    shape: tuple
    offset_words: int
    len_words: int

    @property
    def elements(self) -> int:
        """Number of elements (the product of the shape)."""
        return int(np.prod(self.shape))

    def view(self, words: np.ndarray) -> np.ndarray:
        """The tensor inside a payload of `words` (`<f4`), without copying."""
        span = words[self.offset_words : self.offset_words + self.len_words]
        if self.dtype == np.dtype("u1"):
            return span.view(np.uint8)[: self.elements].reshape(self.shape)
        return span.reshape(self.shape)


@dataclass
class TopicContract:
    """Everything about one data topic: its service, its types, its payload's layout."""

    key: str
    service: str
    producer: Optional[str]
    kind: str  # "tensors" or "struct"
    ipc: dict
    payload_doc: dict
    header_ctype: type
    header_dtype: np.dtype
    payload_ctype: type  # the ctypes element of a slice, or the struct
    tensors: List[TensorSpec]
    layout_id: Optional[int]
    words: Optional[int]
    struct_dtype: Optional[np.dtype]
    raw: dict

    def doc(self) -> dict:
        """The topic's part of the contract document."""
        return self.raw

    def tensor(self, name: str) -> TensorSpec:
        """The tensor called `name`."""
        for t in self.tensors:
            if t.name == name:
                return t
        raise ContractError(f"{self.key} has no tensor `{name}` (it has: {', '.join(t.name for t in self.tensors)})")

    @property
    def payload_bytes(self) -> int:
        """Bytes of one payload."""
        return self.words * 4 if self.kind == "tensors" else self.payload_doc["bytes"]


def _check_type(topic: str, what: str, detail: dict, ctype: type) -> None:
    size, align = ctypes.sizeof(ctype), ctypes.alignment(ctype)
    if (size, align) != (detail["size"], detail["alignment"]):
        raise ContractError(
            f"{topic}: the {what} {detail['type_name']} is {detail['size']} B aligned to "
            f"{detail['alignment']} in Rust, {size} B aligned to {align} here"
        )


class Contract:
    """The contract document of one pipeline configuration."""

    def __init__(self, doc: dict) -> None:
        self.doc = doc
        self.schema_version: int = doc["schema_version"]
        self.service_prefix: str = doc["service_prefix"]
        self.iceoryx2: dict = doc["iceoryx2"]
        self.config_hash = int(doc["identity"]["config_hash"], 16)
        self.weights_hash = int(doc["identity"]["weights_hash"], 16)
        self.validity_bits: Dict[str, int] = dict(doc["validity_bits"])
        self.topics: Dict[str, TopicContract] = {k: self._topic(k, t) for k, t in doc["topics"].items()}

    @classmethod
    def load(cls, path: str) -> "Contract":
        """Reads the document from a file (`aligndrive contracts --config CFG --out FILE`)."""
        with open(path, encoding="utf-8") as f:
            return cls(json.load(f))

    @classmethod
    def from_command(
        cls, config: Optional[str] = None, aligndrive: str = "aligndrive", env: Optional[dict] = None
    ) -> "Contract":
        """Runs `aligndrive contracts --json [--config CONFIG]` (the prefixes of the
        environment apply, as for `aligndrive run`) and reads its document."""
        cmd = [aligndrive, "contracts", "--json"] + (["--config", config] if config else [])
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, env=env or dict(os.environ))
        except FileNotFoundError as e:
            raise ContractError(
                f"cannot run {aligndrive!r} ({e}): pass the path of the aligndrive binary "
                "(target/release/aligndrive) or a document from `aligndrive contracts --out FILE`"
            ) from None
        if out.returncode != 0:
            raise ContractError(f"{' '.join(cmd)} failed: {out.stderr.strip()}")
        return cls(json.loads(out.stdout))

    def topic(self, key: str) -> TopicContract:
        """The topic `key` (`longitudinal/plan`), or a `/`-prefixed MCAP channel name."""
        t = self.topics.get(key.lstrip("/"))
        if t is None:
            raise ContractError(f"no data topic {key!r}; the contract has: {', '.join(self.topics)}")
        return t

    def reasons(self, validity: int) -> List[str]:
        """The names of the validity bits set in `validity` (empty: valid)."""
        return [n for n, bit in self.validity_bits.items() if validity & bit]

    def _topic(self, key: str, t: dict) -> TopicContract:
        h = t["header"]
        ipc = t["ipc"]
        desc_size = sum(np.dtype(f["type"]).itemsize * f["count"] for f in h["tensor_desc"])
        desc_dtype = _field_dtype(h["tensor_desc"], None, desc_size)
        header_dtype = _field_dtype(h["fields"], desc_dtype, h["bytes"])
        desc_ctype = _ctype("TensorDesc", h["tensor_desc"], None, None)
        header_ctype = _ctype("FrameHeader", h["fields"], desc_ctype, ipc["user_header_type"]["type_name"])
        _check_type(key, "user header", ipc["user_header_type"], header_ctype)
        p = t["payload"]
        tensors: List[TensorSpec] = []
        layout_id = words = struct_dtype = None
        if p["kind"] == "tensors":
            elem = _SLICE_ELEMENTS.get(ipc["payload_type"]["type_name"])
            if elem is None or ipc["payload_type"]["variant"] != "dynamic":
                raise ContractError(f"{key}: unsupported tensor payload type {ipc['payload_type']}")
            payload_ctype: type = elem
            _check_type(key, "payload element", ipc["payload_type"], payload_ctype)
            layout_id, words = int(p["layout_id"], 16), p["words"]
            for s in p["tensors"]:
                tensors.append(
                    TensorSpec(
                        name=s["name"],
                        dtype=_TENSOR_DTYPES[s["dtype"]],
                        dtype_code=s["dtype_code"],
                        shape=tuple(s["shape"]),
                        offset_words=s["offset_words"],
                        len_words=s["len_words"],
                    )
                )
        elif p["kind"] == "struct":
            payload_ctype = _ctype(p["type"], p["fields"], None, ipc["payload_type"]["type_name"])
            _check_type(key, "payload", ipc["payload_type"], payload_ctype)
            struct_dtype = _field_dtype(p["fields"], None, p["bytes"])
        else:
            raise ContractError(f"{key}: unknown payload kind {p['kind']!r}")
        return TopicContract(
            key=key,
            service=ipc["service"],
            producer=t.get("producer"),
            kind=p["kind"],
            ipc=ipc,
            payload_doc=p,
            header_ctype=header_ctype,
            header_dtype=header_dtype,
            payload_ctype=payload_ctype,
            tensors=tensors,
            layout_id=layout_id,
            words=words,
            struct_dtype=struct_dtype,
            raw=t,
        )

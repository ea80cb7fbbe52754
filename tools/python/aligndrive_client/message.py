"""Decoding one message (a `FrameHeader` then the payload) with numpy, checked against the
contract as a Rust consumer checks it (`TensorLayout::check`): schema version, declared
layout (count, id, every tensor's offset, length, shape and dtype), payload length and the
pipeline identity."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Union

import numpy as np

from .contract import Contract, ContractError, TopicContract

Buffer = Union[bytes, bytearray, memoryview, np.ndarray]


def _scalar(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else v


class Message:
    """One decoded message of a data topic.

    `header` maps every header field to its value (scalars as Python numbers, arrays as
    numpy arrays; `tensors` is the declared layout, a structured array of `n_tensors` rows).
    Tensor topics: `tensors` maps each tensor name to a numpy array of its shape; `msg[name]`
    is the same. Struct topics (`control/command`, `vehicle/state`): `fields` maps each field
    to its value, and `msg[name]` too.

    A message received with `copy=False` holds read-only views into the iceoryx2 sample; they
    are valid until `release()` (or the message is garbage collected), never after.
    """

    def __init__(
        self,
        topic: TopicContract,
        header: Dict[str, Any],
        tensors: Dict[str, np.ndarray],
        fields: Dict[str, Any],
        contract: Contract,
        sample: Any = None,
    ) -> None:
        self.topic = topic
        self.header = header
        self.tensors = tensors
        self.fields = fields
        self._contract = contract
        self._sample = sample

    @property
    def frame_id(self) -> int:
        """The camera frame this message derives from."""
        return self.header["frame_id"]

    @property
    def valid(self) -> bool:
        """True when the producer set no validity reason."""
        return self.header["validity"] == 0

    @property
    def reasons(self) -> List[str]:
        """The validity reasons the producer set (empty: valid)."""
        return self._contract.reasons(self.header["validity"])

    def __getitem__(self, name: str) -> Any:
        if self.topic.kind == "tensors":
            if name not in self.tensors:
                raise KeyError(f"{self.topic.key} has no tensor {name!r}")
            return self.tensors[name]
        if name not in self.fields:
            raise KeyError(f"{self.topic.key} has no field {name!r}")
        return self.fields[name]

    def release(self) -> None:
        """Gives a zero-copy message's sample back to iceoryx2 (its views become invalid)."""
        if self._sample is not None:
            self._sample.delete()
            self._sample = None

    def __enter__(self) -> "Message":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()

    def __repr__(self) -> str:
        what = (
            ", ".join(f"{k}{list(v.shape)}" for k, v in self.tensors.items())
            if self.topic.kind == "tensors"
            else ", ".join(self.fields)
        )
        return f"<Message {self.topic.key} frame {self.frame_id} valid={self.valid}: {what}>"


def decode_header(topic: TopicContract, buf: Buffer) -> Dict[str, Any]:
    """The header fields of `buf` (at least the header's bytes), as a dict (copied)."""
    b = np.frombuffer(buf, dtype=np.uint8, count=topic.header_dtype.itemsize)
    rec = b.view(topic.header_dtype)[0]
    out: Dict[str, Any] = {}
    for name in topic.header_dtype.names:
        v = rec[name]
        out[name] = np.array(v) if isinstance(v, np.ndarray) else _scalar(v)
    out["tensors"] = out["tensors"][: out["n_tensors"]]
    return out


def check_header(
    contract: Contract, topic: TopicContract, h: Dict[str, Any], payload_bytes: int, identity: bool = True
) -> None:
    """Raises `ContractError` if the header or the payload length disagrees with the contract
    (and, with `identity`, if another pipeline sent it)."""
    where = f"{topic.key} frame {h['frame_id']}"
    if h["schema_version"] != contract.schema_version:
        raise ContractError(
            f"{where}: schema version {h['schema_version']}, the contract document is v"
            f"{contract.schema_version} (regenerate it with the running build's `aligndrive contracts`)"
        )
    if identity and (h["config_hash"], h["weights_hash"]) != (contract.config_hash, contract.weights_hash):
        raise ContractError(
            f"{where}: sent by another pipeline (config hash {h['config_hash']:#018x}, weights hash "
            f"{h['weights_hash']:#018x}; the contract is {contract.config_hash:#018x}, "
            f"{contract.weights_hash:#018x}): generate the document from the configuration the "
            "pipeline runs with, under the same ALIGNDRIVE_* prefixes"
        )
    if topic.kind == "tensors":
        if h["n_tensors"] != len(topic.tensors) or h["layout_id"] != topic.layout_id:
            raise ContractError(
                f"{where}: declared layout has {h['n_tensors']} tensors (id {h['layout_id']:#018x}), "
                f"the contract {len(topic.tensors)} (id {topic.layout_id:#018x})"
            )
        for i, (d, s) in enumerate(zip(h["tensors"], topic.tensors)):
            rank = int(d["rank"])
            got = (int(d["offset"]), int(d["len"]), tuple(int(x) for x in d["shape"][:rank]), int(d["dtype"]))
            want = (s.offset_words, s.len_words, s.shape, s.dtype_code)
            if got != want:
                raise ContractError(
                    f"{where}: declared tensor #{i} (`{s.name}`) is offset/len/shape/dtype {got}, "
                    f"the contract says {want}"
                )
    if payload_bytes != topic.payload_bytes:
        raise ContractError(f"{where}: payload holds {payload_bytes} B, the contract needs {topic.payload_bytes} B")


def decode_payload(topic: TopicContract, payload: Buffer, copy: bool = True) -> tuple:
    """`(tensors, fields)` of a payload: numpy arrays per tensor (views unless `copy`), or the
    struct's fields."""
    if topic.kind == "tensors":
        words = np.frombuffer(payload, dtype="<f4", count=topic.words)
        tensors = {}
        for s in topic.tensors:
            v = s.view(words)
            if copy:
                v = v.copy()
            else:
                v.flags.writeable = False
            tensors[s.name] = v
        return tensors, {}
    rec = np.frombuffer(payload, dtype=np.uint8, count=topic.struct_dtype.itemsize).view(topic.struct_dtype)[0]
    fields = {}
    for name in topic.struct_dtype.names:
        v = rec[name]
        fields[name] = np.array(v) if isinstance(v, np.ndarray) else _scalar(v)
    return {}, fields


def decode(contract: Contract, topic_key: str, data: Buffer, copy: bool = True, identity: bool = True) -> Message:
    """Decodes one recorded message: the header's bytes then the payload's, as the MCAP
    recorder writes them (`aligndrive run --record`), checked against the contract (with
    `identity`, also that the contract's pipeline sent it)."""
    topic = contract.topic(topic_key)
    mv = memoryview(data).cast("B")
    n = topic.header_dtype.itemsize
    if len(mv) < n:
        raise ContractError(f"{topic.key}: a message of {len(mv)} B is shorter than the {n} B header")
    h = decode_header(topic, mv[:n])
    check_header(contract, topic, h, len(mv) - n, identity)
    tensors, fields = decode_payload(topic, mv[n:], copy=copy)
    return Message(topic, h, tensors, fields, contract)

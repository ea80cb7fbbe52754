"""Subscribing to a running pipeline's topics through iceoryx2's own Python bindings.

The node joins the pipeline's iceoryx2 instance with the configuration the pipeline's
processes load (the contract document carries it, prefix applied), and every service is
opened with the payload and user-header type details the Rust publishers declare, so
iceoryx2's type check passes only when the contract matches the running build.

A client takes one subscriber slot per topic: each topic admits its pipeline consumers plus
one observer (`aligndrive top`, `aligndrive record`, or this client), one at a time.
"""

from __future__ import annotations

import ctypes
import os
import tempfile
import time
from typing import Any, Iterator, Optional

import iceoryx2 as iox
import numpy as np

from .contract import Contract, ContractError, TopicContract
from .message import Message, check_header, decode_header, decode_payload


def iceoryx2_config(contract: Contract) -> Any:
    """The pipeline's iceoryx2 configuration (root path, prefix, every [global] setting)."""
    fd, path = tempfile.mkstemp(prefix="aligndrive-iceoryx2-", suffix=".toml")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(contract.iceoryx2["config_toml"])
        cfg = iox.config.from_file(iox.FilePath.new(path))
    finally:
        os.unlink(path)
    got = str(cfg.global_cfg.prefix)
    if f'"{contract.iceoryx2["prefix"]}"' not in got:
        raise ContractError(f"iceoryx2 loaded prefix {got}, the contract says {contract.iceoryx2['prefix']!r}")
    return cfg


class Subscriber:
    """A subscriber of one data topic, with the topic's event listener for wake-ups."""

    def __init__(self, client: "Client", topic: TopicContract, service: Any, listener: Any) -> None:
        self.topic = topic
        self._client = client
        self._service = service
        self._sub = service.subscriber_builder().buffer_size(topic.ipc["subscriber_buffer"]).create()
        self._listener = listener

    def receive(self, copy: bool = True) -> Optional[Message]:
        """The oldest queued message, or `None`. With `copy=False` the tensors are read-only
        views into shared memory, valid until `Message.release()` (at most
        `ipc.subscriber_borrowed` messages may be held at once)."""
        sample = self._sub.receive()
        if sample is None:
            return None
        try:
            msg = self._decode(sample, copy)
        except Exception:
            sample.delete()
            raise
        if copy:
            sample.delete()
        return msg

    def wait(self, timeout: float, copy: bool = True) -> Optional[Message]:
        """The next message, waiting up to `timeout` seconds for the producer's notification;
        `None` if none came."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.receive(copy)
            if msg is not None:
                return msg
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            # Wake on the producer's data event (or any other of its events); re-check the queue.
            self._listener.timed_wait(iox.Duration.from_secs_f64(min(left, 0.1)))

    def messages(self, timeout: float, copy: bool = True) -> Iterator[Message]:
        """Messages as they come, until none came for `timeout` seconds."""
        while True:
            msg = self.wait(timeout, copy)
            if msg is None:
                return
            yield msg

    def _decode(self, sample: Any, copy: bool) -> Message:
        t = self.topic
        hsize = ctypes.sizeof(t.header_ctype)
        hbuf = (ctypes.c_ubyte * hsize).from_address(sample.user_header_ptr)
        h = decode_header(t, memoryview(hbuf))
        if t.kind == "tensors":
            nbytes = sample.header.number_of_elements * ctypes.sizeof(t.payload_ctype)
        else:
            nbytes = ctypes.sizeof(t.payload_ctype)
        check_header(self._client.contract, t, h, nbytes)
        pbuf = (ctypes.c_ubyte * nbytes).from_address(sample.payload_ptr)
        tensors, fields = decode_payload(t, np.frombuffer(pbuf, dtype=np.uint8), copy=copy)
        return Message(t, h, tensors, fields, self._client.contract, None if copy else sample)

    def close(self) -> None:
        """Drops the subscriber (frees the observer slot)."""
        self._sub.delete()
        self._listener.delete()


class Client:
    """An iceoryx2 node in the pipeline's instance, subscribing to its data topics."""

    def __init__(self, contract: Contract, node_name: str = "aligndrive_python") -> None:
        self.contract = contract
        iox.set_log_level_from_env_or(iox.LogLevel.Error)
        self._config = iceoryx2_config(contract)
        self.node = (
            iox.NodeBuilder.new()
            .name(iox.NodeName.new(node_name))
            .config(self._config)
            .signal_handling_mode(iox.SignalHandlingMode.Disabled)
            .create(iox.ServiceType.Ipc)
        )

    def subscribe(self, topic_key: str, timeout: float = 0.0) -> Subscriber:
        """Subscribes to `topic_key` (`longitudinal/plan`, `control/command`, ...), waiting up
        to `timeout` seconds for its producer to create the service."""
        t = self.contract.topic(topic_key)
        name = iox.ServiceName.new(t.service)
        payload = iox.Slice[t.payload_ctype] if t.kind == "tensors" else t.payload_ctype
        deadline = time.monotonic() + timeout
        while True:
            try:
                service = (
                    self.node.service_builder(name)
                    .publish_subscribe(payload)
                    .user_header(t.header_ctype)
                    .open()
                )
                event = self.node.service_builder(name).event().open()
                break
            except (iox.PublishSubscribeOpenError, iox.EventOpenError) as e:
                if "DoesNotExist" in repr(e) and time.monotonic() < deadline:
                    time.sleep(0.05)
                    continue
                hint = (
                    " (start the pipeline first, with the same configuration and ALIGNDRIVE_* prefixes)"
                    if "DoesNotExist" in repr(e)
                    else " (the contract document does not match the running pipeline's build: "
                    "regenerate it with its `aligndrive contracts`)"
                    if "Incompatible" in repr(e)
                    else ""
                )
                raise ContractError(f"cannot open {t.service}: {e!r}{hint}") from None
        try:
            listener = event.listener_builder().create()
        except iox.ListenerCreateError as e:
            raise ContractError(f"{t.service}: no listener slot ({e!r}): another observer holds it") from None
        try:
            return Subscriber(self, t, service, listener)
        except iox.SubscriberCreateError as e:
            listener.delete()
            raise ContractError(
                f"{t.service}: no subscriber slot ({e!r}): the topic admits one observer beside the "
                "pipeline (`aligndrive top`, `aligndrive record` / `run --record`, or one client)"
            ) from None

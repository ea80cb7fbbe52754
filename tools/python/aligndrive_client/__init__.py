"""Read AlignDrive-RT's topics from Python.

    from aligndrive_client import Client, Contract
    contract = Contract.from_command(config="config/tiny.toml", aligndrive="target/release/aligndrive")
    client = Client(contract)
    plans = client.subscribe("longitudinal/plan", timeout=30)
    msg = plans.wait(timeout=5)
    print(msg.frame_id, msg["waypoints"])

Everything about the layouts comes from `aligndrive contracts --json` (see `contract`);
`recording.messages` decodes an MCAP recording with the same decoder.
"""

from .client import Client, Subscriber, iceoryx2_config
from .contract import Contract, ContractError, TensorSpec, TopicContract
from .message import Message, check_header, decode, decode_header, decode_payload
from . import recording

__all__ = [
    "Client",
    "Contract",
    "ContractError",
    "Message",
    "Subscriber",
    "TensorSpec",
    "TopicContract",
    "check_header",
    "decode",
    "decode_header",
    "decode_payload",
    "iceoryx2_config",
    "recording",
]

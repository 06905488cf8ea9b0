"""The wire protocol: key expressions, message schemas (with SCHEMA_VERSION), the codec.

Every process talks to every other only through messages defined here; see
protocol/README.md for the language-independent specification.
"""

from protocol.codec import SCHEMA_VERSION, Message, ProtocolError, decode, encode
from protocol.keys import Keys
from protocol.rejections import RejectionCounter
from protocol.schemas import SCHEMAS

__all__ = [
    "SCHEMAS", "SCHEMA_VERSION", "Keys", "Message", "ProtocolError", "RejectionCounter", "decode", "encode",
]

"""One episode MCAP file, undecoded: every message's CDR bytes, the schema texts, the metadata records.

The low level both bag modules need: `bags.reader.read_episode` decodes what this returns, and
`bags.writer.recover_partial` copies it into a new file. It imports `bags.layout` only, never
either of them. A `.partial` left by a killed recorder is read up to its last complete chunk
(`complete=False`); any other damage raises `BagError` with the file name and the reason.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

from preflow_ros.bags.layout import PARTIAL_SUFFIX, PROFILE, BagError, metadata_payload


@dataclass
class RawMessage:
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int
    qos: list[dict]


@dataclass
class RawBag:
    path: Path
    schemas: dict[str, str]                 # type name -> ros2msg text
    messages: list[RawMessage]              # in log-time order
    metadata: dict[str, dict]               # record name -> its 'json' payload (or the raw map)
    complete: bool                          # footer read (False for a truncated .partial)
    problem: str | None = None              # why reading stopped early, for partial files


def _read_records(path: Path):
    """Yield MCAP records with CRC checks; the caller decides whether truncation is fatal."""
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True, record_size_limit=1 << 30).records


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _starts_like_mcap(path: Path) -> bool:
    """True for an MCAP file, or for one cut off before its magic was complete (a kill at open)."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    return MCAP_MAGIC.startswith(head)


def read_raw(path: str | Path) -> RawBag:
    """Every message (undecoded), schema and metadata record of one episode file."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError

    path = Path(path)
    if not path.is_file():
        raise BagError(f"bag not found: {path}")
    schemas, channels, messages, metadata = {}, {}, [], {}
    complete, problem = False, None
    try:
        for rec in _read_records(path):
            if isinstance(rec, Header) and rec.profile != PROFILE:
                raise BagError(f"{path}: MCAP profile is {rec.profile!r}, not a ROS 2 bag ({PROFILE!r})")
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                messages.append(rec)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = metadata_payload(rec.metadata)
            elif isinstance(rec, Footer):
                complete = True
    except (McapError, CRCValidationError, struct.error, EOFError, ValueError, OSError) as e:
        if isinstance(e, BagError):
            raise
        problem = f"{type(e).__name__}: {e}"
        # A `.partial` may stop anywhere, even before its first message (no schema yet): whatever was
        # read is what it holds. A finished file must be whole, and a partial must at least be MCAP.
        if not path.name.endswith(PARTIAL_SUFFIX) or not _starts_like_mcap(path):
            raise BagError(f"{path} is not a readable MCAP bag (corrupt or truncated: {problem})") from None
    return RawBag(path, {s.name: s.data.decode() for s in schemas.values()},
                  _raw_messages(messages, channels, schemas), metadata, complete, problem)


def _raw_messages(messages, channels, schemas) -> list[RawMessage]:
    from preflow_ros.bags.ros2msg import parse_qos

    out = []
    for m in sorted(messages, key=lambda m: m.log_time):  # stable: file order within a timestamp
        ch = channels.get(m.channel_id)
        if ch is None or ch.schema_id not in schemas:
            continue  # a channel record lost with a truncated tail; its messages cannot be decoded
        out.append(RawMessage(ch.topic, schemas[ch.schema_id].name, bytes(m.data), m.log_time, m.publish_time,
                              parse_qos(ch.metadata.get("offered_qos_profiles", ""))))
    return out


__all__ = ["RawBag", "RawMessage", "read_raw"]

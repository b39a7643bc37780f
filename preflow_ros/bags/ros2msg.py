"""ROS 2 message type facts a bag needs: type names, `ros2msg` schema text, type hashes, QoS text.

rosbag2's MCAP plugin stores each type's `.msg` file followed by every dependency's, each behind a
`====...==\\nMSG: pkg/Type` delimiter (rosbag2_storage_mcap `message_definition_cache.cpp`). We
build the same text from the `.msg` files the message packages install under `share/<pkg>/msg/`,
so readers without ROS (mcap_ros2, rosbags, Foxglove) can decode the bag. Pure Python: no rclpy.

Encoding uses `mcap_ros2._dynamic.serialize_dynamic`, a private function: mcap_ros2 encodes publicly only inside
its own `Writer`, which would own the file and its records. So setup.py pins mcap-ros2-support to the version
tested, and tests/test_bag_writer.py fails by name (and on the exact bytes) if an upgrade moves it. Decoding
(`reader.py`) uses the public `mcap_ros2.decoder.DecoderFactory`.
"""
from __future__ import annotations

import functools
import importlib
import json
import os
import re
import sys
from pathlib import Path

import yaml
from mcap_ros2._dynamic import serialize_dynamic

DELIMITER = "=" * 80 + "\n"
PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
              "int32", "uint32", "int64", "uint64", "string", "wstring"}
# A field line starts with its type (`pkg/Type`, `Type`, `float64[]`, `string<=8`); comments start with '#'.
_FIELD_TYPE = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_/]*)(?:\[[^\]]*\])?(?:<=\d+)?\s+\S", re.MULTILINE)
# rmw's "infinite" duration, as rosbag2 records it for default deadline/lifespan/lease.
INFINITE = {"sec": 9223372036, "nsec": 854775807}


class MessageTypeError(ValueError):
    """A message type whose definition cannot be found in any installed `share/<pkg>/msg`."""


def type_name(msg_or_cls) -> str:
    """'sensor_msgs/msg/JointState' for an rclpy message instance or class."""
    cls = msg_or_cls if isinstance(msg_or_cls, type) else type(msg_or_cls)
    parts = cls.__module__.split(".")  # sensor_msgs.msg._joint_state
    if len(parts) < 2 or parts[1] != "msg":
        raise MessageTypeError(f"{cls!r} is not a generated ROS 2 message class")
    return f"{parts[0]}/msg/{cls.__name__}"


def message_class(name: str):
    """Import the rclpy class for 'pkg/msg/Type' (requires the message package's Python module)."""
    pkg, _, cls = _split(name)
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), cls)
    except (ImportError, AttributeError) as e:
        raise MessageTypeError(f"message type {name} is not installed for Python ({e})") from e


def _split(name: str) -> tuple[str, str, str]:
    parts = name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise MessageTypeError(f"not a ROS 2 type name: {name!r} (expected pkg/msg/Type)")


def _share_candidates(package: str) -> list[Path]:
    """Where `share/<pkg>` may be: the ament index (a sourced ROS install), then this interpreter's
    prefix and the prefix above the package's Python module (the PyPI wheels' layout)."""
    out = [Path(p) / "share" / package for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    out.append(Path(sys.prefix) / "share" / package)
    try:
        module_file = importlib.import_module(package).__file__ or ""
        out += [parent / "share" / package for parent in Path(module_file).resolve().parents]
    except ImportError:
        pass
    return out


@functools.lru_cache(maxsize=None)
def _definition_file(name: str, ext: str) -> Path:
    pkg, ns, cls = _split(name)
    for share in _share_candidates(pkg):
        candidate = share / ns / f"{cls}{ext}"
        if candidate.is_file():
            return candidate
    raise MessageTypeError(f"no {ns}/{cls}{ext} for {name} in any share/{pkg} (is the package installed?)")


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for field_type in _FIELD_TYPE.findall(text):
        if field_type in PRIMITIVES:
            continue
        if field_type == "Header":  # ROS 1 shorthand still accepted by rosidl
            deps.add("std_msgs/Header")
        else:
            deps.add(field_type if "/" in field_type else f"{package}/{field_type}")
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def message_definition(name: str) -> str:
    """Full `ros2msg` text for 'pkg/msg/Type': its .msg then each dependency once, depth first."""
    seen: set[str] = set()

    def expand(dep_name: str) -> str:
        pkg, _, _ = _split(dep_name)
        text = _definition_file(dep_name, ".msg").read_text()
        for dep in _dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                text += "\n" + DELIMITER + f"MSG: {dep}\n" + expand(dep)
        return text

    return expand(name)


@functools.lru_cache(maxsize=None)
def type_hash(name: str) -> str:
    """The RIHS01 type hash Jazzy records per topic ('' when the package ships no .json)."""
    try:
        description = json.loads(_definition_file(name, ".json").read_text())
    except MessageTypeError:
        return ""
    for entry in description.get("type_hashes", []):
        if entry.get("type_name") == name:
            return entry.get("hash_string", "")
    return ""


def qos_dict(depth: int = 10, reliability: str = "reliable", durability: str = "volatile",
             history: str = "keep_last") -> dict:
    """One offered QoS profile in rosbag2 metadata version 9 form (Jazzy)."""
    return {"history": history, "depth": depth, "reliability": reliability, "durability": durability,
            "deadline": dict(INFINITE), "lifespan": dict(INFINITE), "liveliness": "automatic",
            "liveliness_lease_duration": dict(INFINITE), "avoid_ros_namespace_conventions": False}


def qos_yaml(profiles: list[dict]) -> str:
    return yaml.safe_dump(profiles, default_flow_style=False, sort_keys=False)


def parse_qos(text: str) -> list[dict]:
    """The channel's `offered_qos_profiles` YAML back into dicts ([] when absent or unreadable)."""
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    return [p for p in profiles if isinstance(p, dict)] if isinstance(profiles, list) else []


def _plain(value):
    """rclpy message -> nested dicts/lists that mcap_ros2's CDR encoder walks."""
    if hasattr(value, "get_fields_and_field_types"):
        return {f: _plain(getattr(value, f)) for f in value.get_fields_and_field_types()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "tolist"):  # array.array / numpy from rclpy's typed sequences
        return value.tolist()
    return value


@functools.lru_cache(maxsize=None)
def _encoder(name: str):
    return serialize_dynamic(name, message_definition(name))[name]


def serialize(msg) -> bytes:
    """CDR bytes of an rclpy message, with zeroed padding and exact length.

    Not `rclpy.serialization.serialize_message`: on Jazzy's PyPI wheels it returns the rmw's
    *estimated* buffer size, so messages with empty sequences carry uninitialised heap bytes in the
    alignment gaps and at the tail (seen: fragments of 'fastrtps_' strings). rosbags rejects those
    as "CDR message size mismatch", and the bytes would differ run to run. rclpy's
    `deserialize_message` reads these bytes back into an equal message. The tail is zero-padded to
    4 bytes, as DDS delivers (and `ros2 bag record` stores) a CDR payload."""
    data = _encoder(type_name(msg))(_plain(msg))
    return data + b"\0" * (-len(data) % 4)

"""PX4's message-format hash, and the start-up check that our message definitions are PX4's.

PX4 (v1.14 on) answers a ``MessageFormatRequest`` on ``/fmu/in/message_format_request`` with a
``MessageFormatResponse`` on ``/fmu/out/message_format_response``: ``success`` and a 32-bit
``message_hash`` of the uORB topic named by the last path component of ``topic_name``
(``/fmu/in/vehicle_command`` -> uORB ``vehicle_command``). A DDS reader or writer whose type
differs from PX4's by one field matches nothing and says nothing, so this hash is the only way
to learn at start that the ``msg/`` folder our types are generated from is not the one the
PX4 on the other end was built from.

Where the algorithm comes from (PX4-Autopilot, release/1.15):

- ``Tools/msg/px_generate_uorb_topic_helper.py``: ``get_message_hash`` =
  ``hash_32_fnv1a(get_message_fields_str_for_message_hash(fields))``, FNV-1a 32-bit (offset
  basis 0x811c9dc5, prime 0x01000193) over the text ``"<type> <name>\\n"`` for every field of
  the .msg file in file order, where ``<type>`` is the field's type as written with any package
  prefix removed and the array suffix kept (``float32[4]``, ``EscReport[8]``); after a field of
  a nested message type come that type's fields, recursively, once (not once per array element).
  Constants and comments are not fields and do not count.
- ``Tools/msg/templates/uorb/msg.cpp.em``: the hash goes into the topic's ``orb_metadata``
  (``ORB_DEFINE(..., message_hash)``).
- ``src/modules/uxrce_dds_client/uxrce_dds_client.cpp``: ``fillMessageFormatResponse`` looks the
  name after the last ``/`` up among the uORB topics and answers ``topic_meta->message_hash``
  with ``success = true``; for a name it does not know it answers ``success = false`` (and a
  ``message_hash`` it never set: ignore it then), and for a ``protocol_version`` other than its
  ``LATEST_PROTOCOL_VERSION`` it answers ``success = false`` without looking.

PX4's own ROS 2 library (px4-ros2-interface-lib, ``message_compatibility_check.cpp``) computes
the same string from the .msg files at run time and compares it the same way.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

FNV1A_32_OFFSET_BASIS = 0x811C9DC5
FNV1A_32_PRIME = 0x01000193

# genmsg's builtin field types: everything else is a nested message (another .msg file).
_BUILTIN_TYPES = frozenset({
    "bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32",
    "int64", "uint64", "float32", "float64", "string", "time", "duration",
})
# genmsg marks these as the header field and PX4's generator skips them.
_HEADER_TYPES = frozenset({"Header", "std_msgs/Header", "roslib/Header"})
_FIELD_RE = re.compile(r"^(?P<type>[A-Za-z_][\w/]*)(?P<array>\[[^\]]*\])?$")
_NAME_RE = re.compile(r"^[A-Za-z_]\w*$")


def hash_32_fnv1a(text: str) -> int:
    """FNV-1a, 32 bit, over the characters' code points, as PX4's ``hash_32_fnv1a``."""
    value = FNV1A_32_OFFSET_BASIS
    for ch in text:
        value = ((value ^ ord(ch)) * FNV1A_32_PRIME) & 0xFFFFFFFF
    return value


def message_fields_text(msg_dir: Path, name: str, _stack: tuple[str, ...] = ()) -> str:
    """The text PX4 hashes for message ``name`` (``msg_dir/<name>.msg``), nested types included.

    Raises ``FileNotFoundError`` for a missing .msg file and ``ValueError`` (naming the file
    and line) for a line that is neither a field, a constant nor a comment, or for a message
    that contains itself.
    """
    path = Path(msg_dir) / f"{name}.msg"
    if name in _stack:
        raise ValueError(f"{path}: message {name} contains itself (via {' -> '.join(_stack)})")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        where = f" (a field type of {_stack[-1]}.msg)" if _stack else ""
        raise FileNotFoundError(f"no message definition {path}{where}") from None
    text = []
    for lineno, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line or "=" in line:  # comment, blank, or constant: not a field
            continue
        parts = line.split()
        if len(parts) != 2 or not _NAME_RE.match(parts[1]):
            raise ValueError(f"{path}:{lineno}: not a field '<type> <name>': {raw.strip()!r}")
        field_type, field_name = parts
        m = _FIELD_RE.match(field_type)
        if m is None:
            raise ValueError(f"{path}:{lineno}: bad field type {field_type!r}")
        base = m.group("type")
        if base in _HEADER_TYPES:
            continue
        bare = base.rsplit("/", 1)[-1]
        text.append(f"{bare}{m.group('array') or ''} {field_name}\n")
        if base not in _BUILTIN_TYPES:
            text.append(message_fields_text(msg_dir, bare, _stack + (name,)))
    return "".join(text)


def message_hash(msg_dir: Path, name: str) -> int:
    """PX4's 32-bit ``message_hash`` of message ``name`` (e.g. ``"VehicleCommand"``) as defined
    by ``msg_dir/<name>.msg``: the value a PX4 built from that folder answers in
    ``MessageFormatResponse.message_hash`` for any topic of that message."""
    return hash_32_fnv1a(message_fields_text(msg_dir, name))


def expected_hashes(msg_dir: Path, topic_types: Mapping[str, str]) -> dict[str, int]:
    """``{topic: message_hash}`` for ``{topic: message name}`` (e.g. from dds_topics.yaml:
    ``{"/fmu/in/vehicle_command": "VehicleCommand"}``)."""
    return {topic: message_hash(msg_dir, msg) for topic, msg in topic_types.items()}


@dataclass(frozen=True)
class FormatMismatch:
    """One topic whose format we cannot confirm is PX4's.

    ``kind``: ``"hash"`` (PX4 knows the topic, its hash differs from ours), ``"unknown"`` (PX4
    answered ``success = false``: it has no uORB topic of that name, or speaks another protocol
    version), ``"no_answer"`` (no response for that topic).
    """
    topic: str
    kind: str
    ours: int
    px4: int | None
    message: str


def check_message_formats(responses: Mapping[str, tuple[bool, int] | None],
                          expected: Mapping[str, int], msg_dir: Path) -> list[FormatMismatch]:
    """Compare PX4's answers ``{topic: (success, message_hash)}`` (``None`` or absent: no
    answer) with our ``expected`` ``{topic: hash}`` from ``msg_dir``; one ``FormatMismatch``
    per topic of ``expected`` that is not confirmed, in the order of ``expected``. Empty: every
    topic is PX4's format."""
    problems = []
    for topic, ours in expected.items():
        answer = responses.get(topic)
        if answer is None:
            problems.append(FormatMismatch(
                topic, "no_answer", ours, None,
                f"{topic}: PX4 did not answer the message format request (ours 0x{ours:08x} "
                f"from {msg_dir}); a PX4 older than v1.14 has no such check"))
            continue
        success, px4 = answer
        if not success:
            problems.append(FormatMismatch(
                topic, "unknown", ours, None,
                f"{topic}: PX4 has no uORB topic '{topic.rsplit('/', 1)[-1]}' (success = false; "
                f"ours 0x{ours:08x} from {msg_dir}): your PX4's msg/ differs from {msg_dir}: "
                f"point the companion at that PX4's msg/ folder"))
        elif (px4 & 0xFFFFFFFF) != ours:
            problems.append(FormatMismatch(
                topic, "hash", ours, px4,
                f"{topic}: message hash ours 0x{ours:08x}, PX4's 0x{px4 & 0xFFFFFFFF:08x}: your "
                f"PX4's msg/ differs from {msg_dir}: point the companion at that PX4's msg/ "
                f"folder"))
    return problems

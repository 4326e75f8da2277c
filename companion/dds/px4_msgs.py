"""PX4's uORB messages as DDS types, built at start from PX4's own ``msg/*.msg`` files.

Over uXRCE-DDS a PX4 topic ``/fmu/out/x`` is the DDS topic ``rt/fmu/out/x`` of type
``px4_msgs::msg::dds_::<Msg>_``, its fields those of ``msg/<Msg>.msg`` in order (constants are
not fields; ``char`` is a byte, as rosidl has it). PX4's agent sends no type description, so a
reader whose type differs from PX4's by one field either matches nothing or decodes garbage,
silently: the types must come from the very PX4 the companion talks to. They are therefore
generated from its definition files, never written out by hand; the set of PX4 v1.15.3 ships
with the companion (``px4_v1_15_3/``), any other PX4 tree is given by path.

A message set is a folder holding ``msg/`` (or the ``msg`` folder itself) and PX4's topic map
``dds_topics.yaml`` (in the folder, or where PX4's source tree has it,
``src/modules/uxrce_dds_client/dds_topics.yaml``).
"""

from __future__ import annotations

import dataclasses
import keyword
import re
import types as pytypes
from pathlib import Path
from typing import Any

import yaml

BUNDLED_DIR = Path(__file__).resolve().parent / "px4_v1_15_3"
BUNDLED_VERSION = "v1.15.3"
TOPIC_MAP_IN_SOURCE = Path("src/modules/uxrce_dds_client/dds_topics.yaml")

_FIELD = re.compile(r"^(?P<type>[A-Za-z_][\w/]*)(?:\[(?P<n>\d+)\])?\s+(?P<name>[A-Za-z_]\w*)\s*(?P<const>=.*)?$")


class Px4MessageError(ValueError):
    """A PX4 message set that cannot be read: names the file and the line."""


def _idl():
    """cyclonedds's IDL layer, imported on first use: a MAVLink-only companion never needs it."""
    try:
        from cyclonedds.idl import IdlStruct
        from cyclonedds.idl import types as T
    except ImportError as exc:     # pragma: no cover - the dds extra is a dependency of the suite
        raise Px4MessageError(f"the DDS link needs CycloneDDS's Python binding (pip install 'cyclonedds==11.0.1', "
                              f"the project's [dds] extra): {exc}") from exc
    return IdlStruct, T


@dataclasses.dataclass(frozen=True)
class Field:
    name: str
    type: str           # a primitive's name or a message's
    length: int         # 0: a scalar; n: a fixed array of n


PRIMITIVE_SIZES = {"bool": 1, "char": 1, "byte": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
                   "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8}


def parse_msg(path: Path) -> tuple[list[Field], dict[str, Any]]:
    """The fields and the constants of one PX4 .msg file."""
    fields: list[Field] = []
    consts: dict[str, Any] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _FIELD.match(line)
        if m is None:
            raise Px4MessageError(f"{path}:{lineno}: not a field or a constant: {raw.strip()!r}")
        typ = m["type"].split("/")[-1]
        if m["const"] is not None:
            text = m["const"][1:].strip()
            try:
                consts[m["name"]] = float(text) if typ.startswith("float") else int(text, 0) if typ != "bool" \
                    else text.lower() in ("1", "true")
            except ValueError:
                raise Px4MessageError(f"{path}:{lineno}: constant {m['name']} = {text!r} is not a "
                                      f"{typ}") from None
            continue
        if keyword.iskeyword(m["name"]):
            raise Px4MessageError(f"{path}:{lineno}: field name {m['name']!r} is a Python keyword")
        fields.append(Field(m["name"], typ, int(m["n"]) if m["n"] else 0))
    return fields, consts


class Px4MessageSet:
    """One PX4 version's messages and topic map: the DDS type of each topic, built on demand."""

    def __init__(self, root: str | Path | None = None, version: str | None = None):
        root = Path(root).expanduser() if root is not None else BUNDLED_DIR
        if root == BUNDLED_DIR and version is None:
            version = BUNDLED_VERSION
        if not root.is_dir():
            raise Px4MessageError(f"PX4 message set {root}: no such folder")
        self.msg_dir = root if (root / "VehicleStatus.msg").is_file() else root / "msg"
        if not (self.msg_dir / "VehicleStatus.msg").is_file():
            raise Px4MessageError(f"PX4 message set {root}: no msg/VehicleStatus.msg (give PX4's source tree, its "
                                  f"msg/ folder, or a folder holding msg/ and dds_topics.yaml)")
        base = self.msg_dir.parent if self.msg_dir.name == "msg" else self.msg_dir
        candidates = [root / "dds_topics.yaml", base / "dds_topics.yaml", base / TOPIC_MAP_IN_SOURCE]
        topic_map = next((p for p in candidates if p.is_file()), None)
        if topic_map is None:
            raise Px4MessageError(f"PX4 message set {root}: no uXRCE-DDS topic map (looked for "
                                  f"{', '.join(str(p) for p in candidates)})")
        self.topic_map_path = topic_map
        self.version = version or "unknown"
        self.root = root
        #: topic ("/fmu/out/vehicle_status") → message name ("VehicleStatus"), PX4's direction
        self.published: dict[str, str] = {}
        self.subscribed: dict[str, str] = {}
        self._read_topic_map(topic_map)
        self._parsed: dict[str, tuple[list[Field], dict[str, Any]]] = {}
        self._types: dict[str, type] = {}
        self._field_names: dict[str, frozenset[str]] = {}

    def _read_topic_map(self, path: Path) -> None:
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise Px4MessageError(f"{path}: not YAML: {exc}") from None
        for key, out in (("publications", self.published), ("subscriptions", self.subscribed),
                         ("subscriptions_multi", self.subscribed)):
            for i, entry in enumerate(doc.get(key) or []):
                try:
                    topic, typ = entry["topic"], entry["type"]
                except (TypeError, KeyError):
                    raise Px4MessageError(f"{path}: {key}[{i}] has no topic and type: {entry!r}") from None
                out[str(topic)] = str(typ).split("::")[-1]

    def parsed(self, name: str) -> tuple[list[Field], dict[str, Any]]:
        if name not in self._parsed:
            path = self.msg_dir / f"{name}.msg"
            if not path.is_file():
                raise Px4MessageError(f"PX4 message {name}: no {path}")
            self._parsed[name] = parse_msg(path)
        return self._parsed[name]

    def constants(self, name: str) -> dict[str, Any]:
        return self.parsed(name)[1]

    def cdr_size(self, name: str) -> int:
        """The message's serialised size in XCDR1 (alignment as CDR: each primitive on its own
        size, counted from the payload's start), without the 4-byte encapsulation header."""
        size = 0

        def walk(msg: str) -> None:
            nonlocal size
            for f in self.parsed(msg)[0]:
                n = max(f.length, 1)
                if f.type in PRIMITIVE_SIZES:
                    s = PRIMITIVE_SIZES[f.type]
                    size += -size % s
                    size += s * n
                else:
                    for _ in range(n):
                        walk(f.type)

        walk(name)
        return size

    def dds_type(self, name: str) -> type:
        """The IdlStruct class of message ``name`` (typename ``px4_msgs::msg::dds_::<name>_``)."""
        cls = self._types.get(name)
        if cls is not None:
            return cls
        IdlStruct, T = _idl()
        prim = {"bool": bool, "char": T.uint8, "byte": T.uint8, "int8": T.int8, "uint8": T.uint8,
                "int16": T.int16, "uint16": T.uint16, "int32": T.int32, "uint32": T.uint32,
                "int64": T.int64, "uint64": T.uint64, "float32": T.float32, "float64": T.float64}
        ann: dict[str, Any] = {}
        for f in self.parsed(name)[0]:
            t = prim.get(f.type) or self.dds_type(f.type)
            ann[f.name] = T.array[t, f.length] if f.length else t
        cls = pytypes.new_class(name, (IdlStruct,), {"typename": f"px4_msgs::msg::dds_::{name}_"},
                                lambda ns: ns.update({"__annotations__": ann, "__module__": __name__}))
        cls = dataclasses.dataclass(cls)
        self._types[name] = cls
        return cls

    def zero(self, name: str):
        """A message of type ``name`` with every field zero (arrays of zeros, nested zeros)."""
        return self.make(name)

    def _zero_value(self, f: Field):
        if f.type in PRIMITIVE_SIZES:
            z: Any = False if f.type == "bool" else 0.0 if f.type.startswith("float") else 0
            return [z] * f.length if f.length else z
        return [self.make(f.type) for _ in range(f.length)] if f.length else self.make(f.type)

    def make(self, name: str, **values):
        """A message of type ``name``: ``values`` given, every other field zero; a field the
        message does not have is a Px4MessageError (a PX4 version whose message lacks it)."""
        fields = self.parsed(name)[0]
        known = self._field_names.get(name)
        if known is None:
            known = self._field_names[name] = frozenset(f.name for f in fields)
        if not known.issuperset(values):
            raise Px4MessageError(f"PX4 {self.version} message {name} has no field(s) "
                                  f"{', '.join(sorted(set(values) - known))} ({self.msg_dir / (name + '.msg')})")
        for f in fields:
            if f.name not in values:
                values[f.name] = self._zero_value(f)
        return self.dds_type(name)(**values)

    def topic_type(self, topic: str, direction: str) -> tuple[str, str]:
        """(DDS topic name, message name) of PX4 topic ``topic`` ("/fmu/out/vehicle_status"),
        which PX4 must ``direction`` ("publish" or "subscribe") in its topic map."""
        table = self.published if direction == "publish" else self.subscribed
        if topic not in table:
            raise Px4MessageError(f"PX4 {self.version} does not {direction} {topic} over uXRCE-DDS "
                                  f"({self.topic_map_path}); it {direction}s: {', '.join(sorted(table))}")
        return "rt" + topic, table[topic]

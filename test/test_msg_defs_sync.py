"""msg_defs/*.msg (the IDL) and hpgm_ros.msg (dataclasses + carriers) cannot drift apart.

Each .msg file is parsed line by line (``type name`` fields, ``type NAME=value`` constants,
``#`` comments) and compared with its dataclass: same field names in the same order (a
``std_msgs/Header header`` is the two dataclass fields ``stamp`` and ``frame_id``), compatible
types, fixed array sizes, equal constants, and a unit/frame comment for every field. The
DiagnosticArray keys and PointCloud2 fields that the codecs emit are checked against the IDL
too. When rosidl's own parser is importable, it must read every file and agree with ours.
"""
from __future__ import annotations

import dataclasses
import pathlib
import re
import typing

import numpy as np
import pytest

from hpgm_ros import msg as hm
from hpgm_ros.msg import samples

REPO = pathlib.Path(__file__).resolve().parents[1]
MSG_DIR = REPO / "msg_defs"
MSG_FILES = sorted(MSG_DIR.glob("*.msg"))

_LINE = re.compile(r"^(?P<type>[A-Za-z][\w/]*(?:\[\d*\])?)\s+(?P<name>[A-Za-z]\w*)\s*(?:=\s*(?P<value>\S.*?))?\s*$")
_PRIMITIVES = {"float64": float, "float32": float, "uint8": int, "uint16": int, "uint32": int, "uint64": int,
               "int8": int, "int16": int, "int32": int, "int64": int, "string": str, "bool": bool}


@dataclasses.dataclass
class IdlField:
    type: str
    name: str
    comment: str  # same-line comment, or the comment block right above


@dataclasses.dataclass
class Idl:
    fields: list[IdlField]
    constants: dict[str, tuple[str, str]]  # NAME -> (type, value text)


def parse_msg(text: str) -> Idl:
    """Minimal .msg parser: fields, constants and the comments documenting each field."""
    fields, constants, block = [], {}, []
    for raw in text.splitlines():
        code, _, comment = raw.partition("#")
        code, comment = code.strip(), comment.strip()
        if not code:
            block = block + [comment] if raw.strip().startswith("#") else []
            continue
        m = _LINE.match(code)
        assert m, f"cannot parse .msg line {raw!r}"
        if m["value"] is not None:
            constants[m["name"]] = (m["type"], m["value"])
        else:
            fields.append(IdlField(m["type"], m["name"], comment or " ".join(block)))
        block = []
    return Idl(fields, constants)


IDLS = {path.stem: parse_msg(path.read_text()) for path in MSG_FILES}


def dataclass_view(idl: Idl) -> list[tuple[str, str]]:
    """IDL fields as the dataclass spells them: (name, idl type), header -> stamp + frame_id."""
    out = []
    for f in idl.fields:
        if f.type == "std_msgs/Header":
            assert f.name == "header"
            out += [("stamp", "builtin_interfaces/Time"), ("frame_id", "string")]
        else:
            out.append((f.name, f.type))
    return out


def test_every_logical_message_has_one_msg_file_and_vice_versa():
    assert MSG_FILES, "msg_defs/ has no .msg files"
    assert set(IDLS) == set(hm.LOGICAL_MESSAGES), (set(IDLS) ^ set(hm.LOGICAL_MESSAGES))


@pytest.mark.parametrize("stem", sorted(IDLS))
def test_fields_match_the_dataclass(stem):
    cls = hm.LOGICAL_MESSAGES[stem]
    idl_names = [name for name, _ in dataclass_view(IDLS[stem])]
    code_names = [f.name for f in dataclasses.fields(cls)]
    assert idl_names == code_names, (
        f"{stem}.msg and {cls.__name__} disagree: only in IDL {sorted(set(idl_names) - set(code_names))}, "
        f"only in code {sorted(set(code_names) - set(idl_names))} (or the order differs)"
    )


@pytest.mark.parametrize("stem", sorted(IDLS))
def test_field_types_match(stem):
    cls = hm.LOGICAL_MESSAGES[stem]
    hints = typing.get_type_hints(cls)
    for name, idl_type in dataclass_view(IDLS[stem]):
        ann = hints[name]
        base, is_array = idl_type.split("[")[0], "[" in idl_type
        if idl_type == "builtin_interfaces/Time":
            assert ann is float, (stem, name, ann)  # float seconds, see hpgm_ros.msg.stamps
        elif is_array and base in _PRIMITIVES:
            assert ann is np.ndarray, (stem, name, ann)
        elif is_array:  # nested message sequence -> tuple of that dataclass
            nested = hm.LOGICAL_MESSAGES[base.split("/")[-1]]
            assert ann == tuple[nested, ...], (stem, name, ann)
        else:
            assert ann is _PRIMITIVES[base], (stem, name, idl_type, ann)


@pytest.mark.parametrize("stem", sorted(IDLS))
def test_fixed_array_sizes_match_samples(stem):
    if stem == "CharacteristicBound":
        stem_obj = samples.random_message("CharacteristicBounds", np.random.default_rng(0)).bounds[0]
    else:
        stem_obj = samples.random_message(stem, np.random.default_rng(0))
    for f in IDLS[stem].fields:
        m = re.search(r"\[(\d+)\]$", f.type)
        if m:
            assert getattr(stem_obj, f.name).size == int(m[1]), (stem, f.name)


@pytest.mark.parametrize("stem", sorted(IDLS))
def test_constants_match(stem):
    cls = hm.LOGICAL_MESSAGES[stem]
    idl = IDLS[stem].constants
    assert "SCHEMA_VERSION" in idl and idl["SCHEMA_VERSION"][0] == "uint8", stem
    code = {k: v for k, v in vars(cls).items() if k.isupper() and not k.startswith("_")}
    assert set(idl) == set(code), (stem, set(idl) ^ set(code))
    for name, (_, value) in idl.items():
        assert int(value) == code[name], (stem, name, value, code[name])


@pytest.mark.parametrize("stem", sorted(IDLS))
def test_every_field_is_documented_with_a_unit_or_frame(stem):
    for f in IDLS[stem].fields:
        assert f.comment, f"{stem}.{f.name} has no comment (unit and frame)"
    # every numeric field names its unit: in its name (_rad, _km, ...) or its comment
    units = re.compile(r"\b(rad|km|km/s|m/s|deg|m|s|nats|nd|nondimensional|dimensionless|particles|"
                       r"unit)\b|_(rad|km|km_s|m_s|deg|m|s)$")
    for f in IDLS[stem].fields:
        if f.type.split("[")[0] == "float64":
            assert units.search(f.comment) or units.search(f.name), f"{stem}.{f.name}: no unit in {f.comment!r}"


def test_diagnostic_keys_are_the_idl_fields():
    objs = samples.random_messages(np.random.default_rng(1))
    for stem in ("AnglesObservation", "PosteriorSummary", "FilterInfo"):
        (status,) = hm.encode(objs[stem]).status
        keys = [kv.key for kv in status.values]
        # header -> header; sensor_id -> hardware_id; everything else one key in IDL order
        expected = [f.name for f in IDLS[stem].fields if f.name not in ("header", "sensor_id")]
        assert keys == ["schema_version"] + expected, stem
    for status, bound in zip(hm.encode(objs["CharacteristicBounds"]).status, objs["CharacteristicBounds"].bounds, strict=True):
        assert [kv.key for kv in status.values] == ["schema_version"] + [f.name for f in IDLS["CharacteristicBound"].fields]
        assert status.name == f"hpgm/CharacteristicBounds/{bound.quantity}"
    tl = samples.random_message("TrackList", np.random.default_rng(3))
    while len(tl.tracks) < 2:
        tl = samples.random_message("TrackList", np.random.default_rng(len(tl.tracks) + 7))
    head, *rest = hm.encode(tl).status
    assert head.name == "hpgm/TrackList" and [kv.key for kv in head.values] == ["schema_version"]
    assert len(rest) == len(tl.tracks)
    for status, t in zip(rest, tl.tracks, strict=True):
        assert [kv.key for kv in status.values] == ["schema_version"] + [f.name for f in IDLS["TrackSummary"].fields]
        assert status.name == f"hpgm/TrackList/{t.track_id}"


def test_pointcloud_fields_cover_the_mixture_idl():
    names = [f.name for f in IDLS["GaussianMixture"].fields]
    assert names == ["header", "weights", "means", "covs"]
    counts = {name: count for name, count, _ in hm.MIXTURE_FIELDS}
    # weights: 1 per row; means: 6 per row (x y z vx vy vz); covs: 21 per row (upper triangle)
    assert counts["weight"] == 1
    assert sum(counts[n] for n in ("x", "y", "z", "vx", "vy", "vz")) == 6
    assert counts["cov"] == 21
    assert set(counts) == {"weight", "x", "y", "z", "vx", "vy", "vz", "cov", "schema_version"}


def test_rosidl_parser_agrees():
    parser = pytest.importorskip("rosidl_adapter.parser")
    for path in MSG_FILES:
        spec = parser.parse_message_string("hpgm_interfaces", path.stem, path.read_text())
        ours = IDLS[path.stem]
        theirs = [(str(f.type).replace("hpgm_interfaces/", ""), f.name) for f in spec.fields]
        assert theirs == [(f.type, f.name) for f in ours.fields], path.name
        assert {c.name: str(c.value) for c in spec.constants} == {k: v for k, (_, v) in ours.constants.items()}


def test_carrier_table_covers_every_top_level_message():
    # CharacteristicBound travels inside CharacteristicBounds, TrackSummary inside TrackList, never alone
    assert set(hm.CARRIERS) == set(hm.LOGICAL_MESSAGES) - {"CharacteristicBound", "TrackSummary"}
    readme = (MSG_DIR / "README.md").read_text()
    for stem in IDLS:
        assert f"{stem}.msg" in readme, f"msg_defs/README.md does not mention {stem}.msg"

"""One registry of the characteristic quantities; the message layer derives from it; the core bounds
class and the message class have different names; the conversions live in msg/convert.py."""
import ast
import json
import pathlib

import numpy as np
import pytest

import hpgm_ros.msg as hm
from hpgm_ros.msg import convert
from hpgm_ros.sensors.characteristics import (
    CHARACTERISTICS,
    SITE_FRAME_QUANTITIES,
    UniformCharacteristics,
    characteristic,
)

PKG = pathlib.Path(__file__).resolve().parents[1] / "hpgm_ros"


def test_registry_is_table_1():
    assert list(CHARACTERISTICS) == ["range", "rates", "energy", "jacobi"]
    assert {n: (c.size, c.unit, c.unit_name, c.frame) for n, c in CHARACTERISTICS.items()} == {
        "range": (1, "km", "km", "site"), "rates": (2, "rad/s", "rad/s", "site"),
        "energy": (1, "nd", "nondimensional", "synodic"), "jacobi": (1, "nd", "nondimensional", "synodic")}
    assert SITE_FRAME_QUANTITIES == ("range", "rates")


def test_message_layer_derives_units_and_sizes_from_the_registry():
    # the wire contract of msg_defs/CharacteristicBound.msg, unchanged
    assert hm.QUANTITY_UNITS == {"range": "km", "rates": "rad/s", "energy": "nd", "jacobi": "nd"}
    assert hm.QUANTITY_SIZES == {"range": 1, "rates": 2, "energy": 1, "jacobi": 1}
    assert hm.QUANTITY_UNITS == {n: c.unit for n, c in CHARACTERISTICS.items()}


def test_core_and_message_classes_have_different_names():
    assert UniformCharacteristics.__name__ != hm.CharacteristicBounds.__name__
    from hpgm_ros.filters import priors
    assert priors.UniformCharacteristics is UniformCharacteristics
    assert not hasattr(priors, "CharacteristicBounds")


def test_conversion_round_trip_and_frames():
    core = UniformCharacteristics({"range": (3e5, 4.5e5), "rates": ([-1e-4, -2e-4], [1e-4, 2e-4]),
                                   "jacobi": (3.0, 3.1)})
    msg = convert.message_from_bounds(core, 1.7e9, "college_station_enu")
    assert [(b.quantity, b.unit, b.frame) for b in msg.bounds] == [
        ("range", "km", "college_station_enu"), ("rates", "rad/s", "college_station_enu"),
        ("jacobi", "nd", "synodic")]
    wire = hm.decode_characteristic_bounds(hm.encode_characteristic_bounds(msg))
    back = convert.bounds_from_message(wire)
    assert back.names == core.names
    for n in core.names:
        np.testing.assert_array_equal(back.bounds[n][0], core.bounds[n][0])
        np.testing.assert_array_equal(back.bounds[n][1], core.bounds[n][1])
    # the node keeps its old names for the same functions
    from hpgm_ros.nodes import characteristics as node
    assert node.to_message is convert.message_from_bounds and node.from_message is convert.bounds_from_message


def test_json_layout_of_core_bounds_is_unchanged():
    d = UniformCharacteristics({"energy": (1.5, 1.6), "rates": (-1e-4, 1e-4)}).as_dict()
    assert json.loads(json.dumps(d)) == {"energy": {"lower": [1.5], "upper": [1.6], "unit": "nondimensional"},
                                         "rates": {"lower": [-1e-4, -1e-4], "upper": [1e-4, 1e-4],
                                                   "unit": "rad/s"}}


def test_evaluation_shapes_follow_the_registry():
    from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel
    x = np.array([[3.0e5, 1.0e5, 5.0e4, 0.1, 0.9, 0.05], [-2.0e5, 3.0e5, -1.0e5, -0.5, -0.3, 0.2]])
    for name, c in CHARACTERISTICS.items():
        v = characteristic(name, x, 60.0, COLLEGE_STATION, FrameModel())
        assert v.shape == ((2,) if c.size == 1 else (2, c.size))
    with pytest.raises(ValueError, match="unknown characteristic"):
        UniformCharacteristics({"mass": (0.0, 1.0)})


def _imports(path: pathlib.Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_characteristics_node_does_not_import_analysis():
    mods = _imports(PKG / "nodes" / "characteristics.py")
    assert not any(m.startswith("hpgm_ros.analysis") for m in mods), mods
    assert "hpgm_ros.scenarios.bounds" in mods


def test_bounds_from_orbit_lives_in_scenarios():
    from hpgm_ros.analysis import experiment
    from hpgm_ros.scenarios import bounds
    assert experiment.bounds_from_orbit is bounds.bounds_from_orbit
    assert bounds.bounds_from_orbit.__module__ == "hpgm_ros.scenarios.bounds"


def test_quantity_tables_are_declared_once():
    """No module but the registry spells out the unit table or the site-frame tuple."""
    needles = ('"energy": "nd"', "'energy': 'nd'", '"energy": "synodic"', 'SITE_FRAME_QUANTITIES = (',
               '"rates": 2')
    hits = [(p.relative_to(PKG).as_posix(), n) for p in PKG.rglob("*.py") for n in needles if n in p.read_text()]
    assert hits == [], hits

"""``characteristics``: publishes uniform bounds on Table-1 characteristics (paper section 4.3).

For every name in ``quantities`` (``range`` km from the site, ``rates`` d az/dt and d el/dt
rad/s as the site sees them, ``energy`` U* and ``jacobi`` nondimensional) the band is

* **derived from the orbit regime** (``regime``: ``nrho_9_2``, ``butterfly_south``,
  ``l2_approach`` or the scenario names ``nrho``, ``butterfly``, ``l2``): the [min, max] of the
  characteristic along the scenario truth over one orbit period (the L2 trajectory: its truth
  span), seen from this site, widened by ``margin`` times its width on each side and to at least
  ``rel_floor`` times its centre (:func:`hpgm_ros.scenarios.bounds.bounds_from_orbit`);
* or **explicit**: ``<name>_lower`` / ``<name>_upper`` (NaN = not given). An explicit value
  replaces the derived one; with ``regime: none`` every requested quantity needs both.

The bounds are latched (reliable + transient_local, depth 1) on ``hpgm/characteristics``, so a
tracker started later still receives them, and republished whenever a parameter changes
(``ros2 param set /characteristics margin 0.2``). They do not depend on time; the stamp is the
frame model's epoch (t = 0).
"""
from __future__ import annotations

import numpy as np
from rclpy.node import Node

from hpgm_ros.msg import carrier_type, encode_characteristic_bounds
from hpgm_ros.msg.convert import bounds_from_message, message_from_bounds
from hpgm_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    LATCHED_QOS,
    TOPIC_CHARACTERISTICS,
    TOPIC_DIAGNOSTICS,
    ParamSpec,
    declare_parameters,
    diagnostic_array,
    diagnostic_status,
    epoch_unix_s,
    frame_model_from,
    frame_params,
    run_node,
    site_frame_id,
    site_from,
    site_params,
    steady_clock,
)
from hpgm_ros.scenarios.bounds import bounds_from_orbit
from hpgm_ros.scenarios.factory import scenario_args
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.characteristics import CHARACTERISTICS, UniformCharacteristics

__all__ = ["CharacteristicsNode", "REGIMES", "PARAMETERS", "derive_bounds", "to_message", "from_message", "main"]

#: Orbit regime -> scenario whose truth defines the bands.
REGIMES: dict[str, str] = {
    "nrho_9_2": "nrho", "nrho": "nrho",
    "butterfly_south": "butterfly", "butterfly": "butterfly",
    "l2_approach": "l2", "l2": "l2",
    "none": "",
}
_NAN = float("nan")

def _explicit_bound_params() -> list[ParamSpec]:
    """``<name>_lower`` / ``<name>_upper`` for every registered quantity (NaN = derive)."""
    out = []
    for name, c in CHARACTERISTICS.items():
        for side in ("lower", "upper"):
            plural = "s" if c.size > 1 else ""
            default = [_NAN] * c.size if c.size > 1 else _NAN
            out.append(ParamSpec(f"{name}_{side}", default,
                                 f"Explicit {side} bound{plural} of {c.label}, {c.unit_name} (NaN = derive)."))
    return out


PARAMETERS = [
    ParamSpec("regime", "nrho_9_2", "Orbit regime the bands are derived from ('none': explicit bounds only).",
              choices=tuple(REGIMES)),
    ParamSpec("quantities", list(CHARACTERISTICS),
              "Characteristics to publish: range (km), rates (rad/s, az and el), energy (U*, nd), jacobi (nd)."),
    ParamSpec("margin", 0.1, "Widening of each derived band, fraction of its width on each side.", 0.0, 100.0),
    ParamSpec("rel_floor", 1e-3, "Smallest derived half-width relative to the band centre (|centre|).", 0.0, 1.0),
    ParamSpec("step_s", 600.0, "Grid spacing of the truth used to derive the bands, s.", 1.0, 86400.0),
    *_explicit_bound_params(),
    *site_params(),
    *frame_params(),
]


def derive_bounds(params: dict, site, model, cache: dict | None = None) -> UniformCharacteristics:
    """Core bounds ``{name: (lo, hi)}`` from the parameters (see the module docstring).

    Raises
    ------
    ValueError
        Unknown quantity, a quantity without bounds under ``regime: none``, or lower > upper.
    """
    names = list(dict.fromkeys(params["quantities"]))
    bad = [n for n in names if n not in CHARACTERISTICS]
    if bad or not names:
        raise ValueError(f"quantities {bad or names} invalid; choose from {', '.join(CHARACTERISTICS)}")
    scenario_name = REGIMES[params["regime"]]
    derived: dict = {}
    if scenario_name:
        key = (scenario_name, site, model)
        cache = {} if cache is None else cache
        if key not in cache:
            # the paper model itself, or the real sky: the orbit carried to the epoch, the parameters' dynamics
            cache[key] = build_scenario(scenario_name, seed=0, site=site,
                                        **scenario_args(model, params.get("dynamics", "ephemeris")))
        derived = bounds_from_orbit(cache[key], names, margin=params["margin"], rel_floor=params["rel_floor"],
                                    step_s=params["step_s"]).bounds
    out = {}
    for name in names:
        n = CHARACTERISTICS[name].size
        lo = np.array(np.broadcast_to(np.asarray(params[f"{name}_lower"], dtype=float), (n,)))
        hi = np.array(np.broadcast_to(np.asarray(params[f"{name}_upper"], dtype=float), (n,)))
        if name in derived:
            lo = np.where(np.isnan(lo), derived[name][0], lo)
            hi = np.where(np.isnan(hi), derived[name][1], hi)
        if np.isnan(lo).any() or np.isnan(hi).any():
            raise ValueError(f"no bounds for {name!r}: set {name}_lower and {name}_upper or choose a regime")
        out[name] = (lo, hi)
    return UniformCharacteristics(out)


#: the core <-> message conversions live in the message layer (kept here under their old names)
to_message = message_from_bounds
from_message = bounds_from_message


class CharacteristicsNode(Node):
    """Latched publisher of characteristic bounds (see the module docstring)."""

    def __init__(self, node_name: str = "characteristics", **kwargs):
        super().__init__(node_name, **kwargs)
        self.params = declare_parameters(self, PARAMETERS)
        self.model = frame_model_from(self.params)
        self.site = site_from(self.params)
        self.site_frame = site_frame_id(self.params)
        self._cache: dict = {}
        self.pub = self.create_publisher(carrier_type("CharacteristicBounds"), TOPIC_CHARACTERISTICS, LATCHED_QOS)
        from diagnostic_msgs.msg import DiagnosticArray

        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        self.bounds = derive_bounds(self.params, self.site, self.model, self._cache)
        self.n_published = 0
        self.publish_bounds()
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._changed)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=steady_clock())

    def publish_bounds(self) -> None:
        msg = to_message(self.bounds, epoch_unix_s(self.model), self.site_frame)
        self.pub.publish(encode_characteristic_bounds(msg))
        self.n_published += 1
        text = "; ".join(f"{n} [{', '.join(f'{a:.6g}' for a in lo)}] .. [{', '.join(f'{b:.6g}' for b in hi)}] "
                         f"{CHARACTERISTICS[n].unit}" for n, (lo, hi) in self.bounds.bounds.items())
        self.get_logger().info(f"bounds ({self.params['regime']}): {text}")

    def _validate(self, params):
        """Refuse a parameter set whose bounds cannot be built (the node keeps the old ones)."""
        from rcl_interfaces.msg import SetParametersResult

        trial = dict(self.params)
        for prm in params:
            trial[prm.name] = list(prm.value) if isinstance(prm.value, (list, tuple)) else prm.value
        if trial.get("regime") not in REGIMES:
            return SetParametersResult(successful=False, reason=f"regime must be one of {', '.join(REGIMES)}")
        try:
            self._pending = derive_bounds(trial, self.site, self.model, self._cache)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _changed(self, params) -> None:
        for prm in params:
            self.params[prm.name] = list(prm.value) if isinstance(prm.value, (list, tuple)) else prm.value
        self.bounds = self._pending
        self.publish_bounds()

    def _publish_diagnostics(self) -> None:
        values = {"regime": self.params["regime"], "quantities": ",".join(self.bounds.names),
                  "published": self.n_published, "subscribers": self.pub.get_subscription_count()}
        self.diag_pub.publish(diagnostic_array(self, [
            diagnostic_status(self.get_fully_qualified_name(), "bounds", "OK", "latched", values)]))


def main(argv=None) -> int:
    """``ros2 run hpgm_ros characteristics [--ros-args ...]``."""
    return run_node(CharacteristicsNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())

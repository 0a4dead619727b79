"""The ``filter.*`` parameters of the tracker and catalog nodes, generated from :class:`FilterConfig`.

Every setting of :class:`~hpgm_ros.filters.hpgm.FilterConfig` is one start-up parameter named by its
dotted path below ``filter`` (``filter.n_particles``, ``filter.pgm1.variant``,
``filter.pgm2.mcmc.n_chains``, ``filter.refine.max_history``, ``filter.propagator``), with the
dataclass default (or the node's own, :data:`NODE_DEFAULTS`) and the description of the
dataclass's docstring; :func:`filter_config_from` builds the configuration back. A new field of a
settings dataclass is a new parameter without an edit here (``docs/NODES.md`` lists them:
:func:`markdown_table`, checked by ``test/test_node_parameters.py``).

ROS parameters have no "unset": a setting whose default is ``None`` ("the method's choice") is
declared with the sentinel of :data:`UNSET` (0), which never is a valid value of it.
"""
from __future__ import annotations

import dataclasses
import logging
import re
from dataclasses import MISSING, fields, is_dataclass
from typing import Any, Iterator

from hpgm_ros.astro.dynamics import BACKENDS
from hpgm_ros.filters.hpgm import METHODS, PGM1_POSTERIORS, FilterConfig
from hpgm_ros.filters.pgm1 import PGM1_VARIANTS
from hpgm_ros.nodes.common import ParamSpec

__all__ = ["PREFIX", "NODE_DEFAULTS", "UNSET", "RANGES", "CHOICES", "LEGACY_NAMES", "filter_settings",
           "filter_parameters", "legacy_parameters", "filter_config_from", "computed_defaults", "markdown_table"]

_log = logging.getLogger("hpgm_ros.nodes")

#: Prefix of every filter parameter.
PREFIX = "filter"
#: Where the node's default differs from the dataclass's, and why (the description says so too).
NODE_DEFAULTS: dict[str, tuple[Any, str]] = {
    "gate_probability": (0.9999, "Node default 0.9999 (d2 > 18.4 refused; the offline default 0 = no gate)."),
}
#: Settings whose dataclass default is None, and the value that stands for it as a parameter.
UNSET: dict[str, Any] = {"pgm1.max_linearization_error": 0.0, "pgm2.prior_components": 0}
#: Inclusive ranges declared with the parameters (an out-of-range value is refused at start-up by
#: rclpy itself; :class:`FilterConfig` validates every setting again).
RANGES: dict[str, tuple[float, float]] = {
    "n_particles": (100, 10_000_000), "n_pgm2": (1, 1000), "n_components": (1, 1000), "min_points": (2, 100_000),
    "pgm2.mcmc.n_chains": (1, 1_000_000), "pgm2.mcmc.burn_in": (0, 100_000), "prior_position_km": (1.0, 1e8),
    "prior_velocity_km_s": (1e-3, 1e4), "gate_probability": (0.0, 0.999999999),
}
#: The values a string setting takes.
CHOICES: dict[str, tuple[str, ...]] = {
    "method": METHODS, "pgm1.variant": PGM1_VARIANTS, "pgm1.posterior": PGM1_POSTERIORS,
    "fuse_order": ("after", "before"), "propagator": BACKENDS, "pgm2.evidence": ("is", "harmonic"),
    "pgm2.resample_from": ("ensembles", "mixture"),
}
#: The parameter names of earlier releases (``-p particles:=5000``, params files written for them)
#: -> the setting they stand for. They are still declared and still work; a value that differs
#: from the default is taken (with a deprecation warning in the log) unless the ``filter.*`` name
#: says otherwise, which is refused as a conflict. ``min_points`` set the clustering's and PGM-II's
#: smallest cluster together, as it did.
LEGACY_NAMES: dict[str, tuple[str, ...]] = {
    "method": ("method",), "particles": ("n_particles",), "n_pgm2": ("n_pgm2",), "components": ("n_components",),
    "min_points": ("min_points", "pgm2.min_points"), "chains": ("pgm2.mcmc.n_chains",),
    "burn_in": ("pgm2.mcmc.burn_in",), "pgm1_variant": ("pgm1.variant",), "pgm1_posterior": ("pgm1.posterior",),
    "prior_position_km": ("prior_position_km",), "prior_velocity_km_s": ("prior_velocity_km_s",),
    "fuse": ("fuse",), "fuse_order": ("fuse_order",), "gate_probability": ("gate_probability",),
}
_ROLE = re.compile(r":[a-z]+:`~?(?:[\w.]*\.)?([^`]+)`")


def _docstring_fields(cls: type) -> dict[str, str]:
    """``name : text`` entries of the numpy-style Attributes section of ``cls`` (names joined by
    commas share the text), as one line of plain text each."""
    out: dict[str, str] = {}
    lines = (cls.__doc__ or "").splitlines()
    names: list[str] = []
    for line in lines:
        m = re.match(r"^    ([a-z_0-9]+(?:, [a-z_0-9]+)*) : (.*)$", line)
        if m:
            names = m.group(1).split(", ")
            for n in names:
                out[n] = m.group(2)
        elif names and line.startswith("        "):
            for n in names:
                out[n] += " " + line.strip()
        else:
            names = []
    return {n: " ".join(_ROLE.sub(r"\1", t).replace("``", "").split()) for n, t in out.items()}


def filter_settings(cls: type = FilterConfig, instance: Any = None, path: str = "") -> Iterator[tuple[str, Any, str]]:
    """(dotted path, default, description) of every leaf setting of ``cls``, in field order."""
    instance = cls() if instance is None else instance
    docs = _docstring_fields(cls)
    for f in fields(cls):
        value = getattr(instance, f.name)
        if is_dataclass(value):
            yield from filter_settings(type(value), value, f"{path}{f.name}.")
        else:
            if f.default is MISSING and f.default_factory is MISSING:  # pragma: no cover - every field has one
                raise TypeError(f"{cls.__name__}.{f.name} has no default")
            yield f"{path}{f.name}", value, docs.get(f.name, "")


def computed_defaults(cls: type = FilterConfig, path: str = "") -> dict[str, str]:
    """Dotted path -> the function that computes its default (``default_factory`` a function, not a
    class: e.g. a propagator backend chosen by what this machine has installed); the docs name the
    function, since the value depends on the machine."""
    out: dict[str, str] = {}
    for f in fields(cls):
        factory = f.default_factory
        if factory is not MISSING and isinstance(factory, type) and is_dataclass(factory):
            out.update(computed_defaults(factory, f"{path}{f.name}."))
        elif factory is not MISSING and not isinstance(factory, type):
            out[f"{path}{f.name}"] = f"{getattr(factory, '__name__', 'computed')}()"
    return out


def _parameter_value(path: str, value: Any) -> Any:
    if value is None:
        return UNSET[path]
    if isinstance(value, tuple):
        return [float(v) if isinstance(v, (int, float)) else v for v in value]
    return value


def filter_parameters() -> list[ParamSpec]:
    """One read-only (start-up) :class:`ParamSpec` per setting, named ``filter.<path>``."""
    out = []
    for path, value, text in filter_settings():
        default = _parameter_value(path, value)
        if path in NODE_DEFAULTS:
            default, why = NODE_DEFAULTS[path]
            text = f"{text} {why}"
        if path in UNSET:
            text += f" {UNSET[path]!r} = the method's default (None in FilterConfig)."
        lo, hi = RANGES.get(path, (None, None))
        out.append(ParamSpec(f"{PREFIX}.{path}", default, text or path, lo, hi, read_only=True,
                             choices=CHOICES.get(path, ())))
    return out


def legacy_parameters() -> list[ParamSpec]:
    """The earlier releases' parameter names (:data:`LEGACY_NAMES`), declared with the same
    default, range and choices as the ``filter.*`` parameter they stand for."""
    specs = {s.name[len(PREFIX) + 1:]: s for s in filter_parameters()}
    out = []
    for old, paths in LEGACY_NAMES.items():
        spec = specs[paths[0]]
        out.append(dataclasses.replace(spec, name=old, description=f"Deprecated name of {spec.name} "
                                       f"(taken when it differs from the default): {spec.description}"))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return bool(a == b)


def _with_legacy(p: dict, node_defaults: dict | None = None) -> dict:
    """``p`` with each legacy name that differs from its default moved onto its ``filter.*`` name(s);
    ``ValueError`` when both are set to different values (``node_defaults``: a node's own defaults
    of ``filter.*`` names, e.g. the catalog's prior box)."""
    defaults = {s.name: s.default for s in filter_parameters()}
    defaults.update(node_defaults or {})   # a node declares the legacy names with its own defaults too
    out = dict(p)
    for old, paths in LEGACY_NAMES.items():
        if old not in p or _same(p[old], defaults[f"{PREFIX}.{paths[0]}"]):
            continue
        for path in paths:
            new = f"{PREFIX}.{path}"
            if new in p and not _same(p[new], defaults[new]) and not _same(p[new], p[old]):
                raise ValueError(f"parameters {old!r} (deprecated) = {p[old]!r} and {new!r} = {p[new]!r} disagree: "
                                 f"set only {new!r}")
            out[new] = p[old]
        _log.warning("parameter %r is deprecated: use %s", old, " and ".join(f"{PREFIX}.{x}" for x in paths))
    return out


def filter_config_from(p: dict, node_defaults: dict | None = None) -> FilterConfig:
    """The :class:`FilterConfig` of the node's ``filter.*`` parameters (``p``: name -> value; a
    missing one keeps the node default; the earlier releases' names, :data:`LEGACY_NAMES`, still
    count; ``node_defaults``: the node's own defaults of ``filter.*`` names, where they differ from
    these); ``ValueError`` naming the setting when one is invalid."""
    p = _with_legacy(p, node_defaults)
    nested: dict[str, Any] = {}
    for spec in filter_parameters():
        path = spec.name[len(PREFIX) + 1:]
        value = p.get(spec.name, spec.default)
        if path in UNSET and value == UNSET[path]:
            value = None
        elif isinstance(value, (list, tuple)):
            value = tuple(value)
        node = nested
        *outer, leaf = path.split(".")
        for name in outer:
            node = node.setdefault(name, {})
        node[leaf] = value
    return FilterConfig.from_dict(nested)


def markdown_table() -> str:
    """The filter parameters as the Markdown table of docs/NODES.md ("Filter parameters")."""
    rows = ["| parameter | default | meaning |", "|---|---|---|"]
    computed = computed_defaults()
    for spec in filter_parameters():
        text = spec.description + (f" One of: {', '.join(spec.choices)}." if spec.choices else "")
        default = computed.get(spec.name[len(PREFIX) + 1:], repr(spec.default))
        rows.append(f"| `{spec.name}` | `{default}` | {text.replace('|', '/')} |")
    return "\n".join(rows) + "\n"


#: The markers around the generated table in docs/NODES.md.
DOC_BEGIN = "<!-- filter-parameters: generated by hpgm_ros.nodes.filter_parameters.markdown_table -->\n"
DOC_END = "<!-- /filter-parameters -->"


def update_docs(path: str) -> bool:
    """Rewrite the generated table of ``path`` (docs/NODES.md) between its markers; True when it changed."""
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    head, sep, rest = text.partition(DOC_BEGIN)
    if not sep or DOC_END not in rest:
        raise ValueError(f"{path}: no generated filter table (markers {DOC_BEGIN.strip()} ... {DOC_END})")
    new = head + DOC_BEGIN + markdown_table() + DOC_END + rest.split(DOC_END, 1)[1]
    if new != text:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(new)
    return new != text


if __name__ == "__main__":  # python -m hpgm_ros.nodes.filter_parameters [docs/NODES.md]
    import sys

    target = sys.argv[1] if len(sys.argv) > 1 else "docs/NODES.md"
    print(f"{target}: {'updated' if update_docs(target) else 'already up to date'}")

"""Snapshots: the whole filter state, its random stream and its fingerprint in one verified file
(layout in the package docstring).
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.filters.hpgm import FilterState
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import HistoryPrior
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.persistence.common import FORMAT_VERSION, MAGIC, ConfigMismatchError, CorruptStateError
from hpgm_ros.tracking.persistence.files import atomic_write, open_regular
from hpgm_ros.tracking.persistence.identity import canonical, fingerprint_mismatch

_DIGEST = 32
_PREFIX = struct.Struct("<IQ")
_DTYPES = {"<f8", "<i8", "<i4", "<u8"}


# ---------------------------------------------------------------------------------- snapshots
@dataclass(frozen=True)
class Snapshot:
    """What a snapshot file holds.

    Attributes
    ----------
    state : the filter estimate (every field of :class:`FilterState`).
    rng_state : ``Generator.bit_generator.state`` of the filter's random generator (dict).
    fingerprint : :func:`config_fingerprint` of the run that wrote it.
    extra : JSON-ready dict of node-level data (counters, ...).
    saved_unix_s : wall time of the write, Unix s.
    processed_ids : :func:`observation_id` of recently processed observations, oldest first
        (stored as a uint64 array: 8 bytes each).
    """

    state: FilterState
    rng_state: Mapping[str, Any]
    fingerprint: str
    extra: dict = field(default_factory=dict)
    saved_unix_s: float = 0.0
    processed_ids: tuple[str, ...] = ()


def _meas_to_json(m: AnglesMeasurement) -> dict:
    """A measurement as JSON: epoch, angles, sigmas, and (when not the defaults) its kind and the
    site it was observed from (deg, deg, m): a multi-site or RA/Dec history must be refitted
    after a restart with the sites and the angle type it was taken with."""
    out: dict = {"t_s": float(m.t_s), "z": [float(v) for v in m.z], "sigma": [float(v) for v in m.sigma_rad]}
    if m.kind != "azel":
        out["kind"] = str(m.kind)
    if m.site is not None:
        out["site"] = m.site.as_dict()
    return out


def _meas_from_json(p: Mapping[str, Any]) -> AnglesMeasurement:
    """Inverse of :func:`_meas_to_json` (a snapshot written before kind and site were kept reads
    as az/el from the sensor model's own site, as it did then)."""
    site = p.get("site")
    return AnglesMeasurement(p["t_s"], np.array(p["z"]), np.array(p["sigma"]), kind=str(p.get("kind", "azel")),
                             site=None if site is None else Site(float(site["lat_deg"]), float(site["lon_deg"]),
                                                                 float(site["h_m"])))


def encode_snapshot(snap: Snapshot) -> bytes:
    """Snapshot -> bytes (layout in the module docstring)."""
    st = snap.state
    arrays: dict[str, np.ndarray] = {}
    if st.particles is not None:
        arrays["particles"] = np.ascontiguousarray(st.particles, dtype="<f8")
    if st.labels is not None:
        lab = np.asarray(st.labels)
        arrays["labels"] = np.ascontiguousarray(lab, dtype="<i8" if lab.dtype.itemsize == 8 else "<i4")
    mix = st.mixture
    if mix is not None:
        for name in ("weights", "means", "covs", "chol", "chol_inv", "log_dets"):
            arrays[f"mixture.{name}"] = np.ascontiguousarray(getattr(mix, name), dtype="<f8")
    hp = st.history_prior
    if hp is not None:   # the refinement's prior of the observations dropped from the history
        for name in ("x_ref", "R", "d"):
            arrays[f"history_prior.{name}"] = np.ascontiguousarray(getattr(hp, name), dtype="<f8")
    if snap.processed_ids:
        arrays["processed_ids"] = np.array([int(i, 16) for i in snap.processed_ids], dtype="<u8")
    table, blobs, offset = [], [], 0
    for name, a in arrays.items():
        b = a.tobytes()
        table.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                      "nbytes": len(b)})
        blobs.append(b)
        offset += len(b)
    header = {
        "format": "hpgm_ros filter snapshot", "version": FORMAT_VERSION, "fingerprint": snap.fingerprint,
        "saved_unix_s": float(snap.saved_unix_s),
        "rng": canonical(snap.rng_state),
        "state": {"t_s": None if st.t_s is None else float(st.t_s), "n_updates": int(st.n_updates),
                  "characteristics_fused": bool(st.characteristics_fused),
                  "pending": [_meas_to_json(m) for m in st.pending],
                  "history": [_meas_to_json(m) for m in st.history],
                  "history_prior": None if hp is None else {"t_s": float(hp.t_s),
                                                            "n_observations": int(hp.n_observations),
                                                            "check_level": float(hp.check_level)}},
        "extra": canonical(snap.extra), "arrays": table,
    }
    hbytes = json.dumps(header, sort_keys=True).encode()
    body = MAGIC + _PREFIX.pack(FORMAT_VERSION, len(hbytes)) + hbytes + b"".join(blobs)
    return body + hashlib.sha256(body).digest()


def decode_snapshot(data: bytes, source: str = "snapshot") -> Snapshot:
    """Bytes -> Snapshot; raises :class:`CorruptStateError` naming ``source`` and the defect."""
    n0 = len(MAGIC) + _PREFIX.size
    if len(data) < n0 + _DIGEST:
        raise CorruptStateError(f"{source}: {len(data)} bytes, too short for a snapshot (truncated?)")
    if data[: len(MAGIC)] != MAGIC:
        raise CorruptStateError(f"{source}: not an hpgm_ros snapshot (bad magic bytes)")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise CorruptStateError(f"{source}: SHA-256 mismatch ({len(data)} bytes): truncated or altered")
    version, hlen = _PREFIX.unpack_from(data, len(MAGIC))
    if version != FORMAT_VERSION:
        raise CorruptStateError(f"{source}: format version {version}, this hpgm_ros reads {FORMAT_VERSION}")
    try:
        header = json.loads(body[n0: n0 + hlen].decode())
        blob = body[n0 + hlen:]
        arrays = {}
        for e in header["arrays"]:
            if e["dtype"] not in _DTYPES:
                raise ValueError(f"array {e['name']} has dtype {e['dtype']}")
            raw = blob[e["offset"]: e["offset"] + e["nbytes"]]
            if len(raw) != e["nbytes"]:
                raise ValueError(f"array {e['name']} is cut short")
            arrays[e["name"]] = np.frombuffer(raw, dtype=np.dtype(e["dtype"])).reshape(e["shape"]).copy()
        s = header["state"]
        mixture = None
        if "mixture.weights" in arrays:
            mixture = _restore_mixture(arrays)
        pending = tuple(_meas_from_json(p) for p in s["pending"])
        history = tuple(_meas_from_json(p) for p in s.get("history", ()))
        hp = s.get("history_prior")
        history_prior = None if hp is None else HistoryPrior(
            float(hp["t_s"]), arrays["history_prior.x_ref"], arrays["history_prior.R"], arrays["history_prior.d"],
            int(hp["n_observations"]), float(hp.get("check_level", 0.0)))
        state = FilterState(t_s=s["t_s"], n_updates=int(s["n_updates"]), particles=arrays.get("particles"),
                            labels=arrays.get("labels"), mixture=mixture,
                            characteristics_fused=bool(s["characteristics_fused"]), pending=pending,
                            history=history, history_prior=history_prior)
        ids = tuple(f"{int(v):016x}" for v in arrays.get("processed_ids", ()))
        return Snapshot(state=state, rng_state=header["rng"], fingerprint=str(header["fingerprint"]),
                        extra=dict(header.get("extra", {})), saved_unix_s=float(header["saved_unix_s"]),
                        processed_ids=ids)
    except CorruptStateError:
        raise
    except (KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
        raise CorruptStateError(f"{source}: unreadable content ({type(exc).__name__}: {exc})") from None


def _restore_mixture(arrays: dict) -> GaussianMixture:
    """Validate through the constructor, then install the saved arrays bit for bit.

    The constructor renormalises the weights (``w / w.sum()`` can move the last bit); the
    saved arrays are what the uninterrupted run holds, so those are kept.
    """
    mix = GaussianMixture(arrays["mixture.weights"], arrays["mixture.means"], arrays["mixture.covs"])
    for name in ("weights", "means", "covs", "chol", "chol_inv", "log_dets"):
        a = arrays[f"mixture.{name}"]
        ref = getattr(mix, name)
        if a.shape != ref.shape or not np.allclose(a, ref, rtol=1e-9, atol=0.0):
            raise ValueError(f"saved mixture.{name} disagrees with the one rebuilt from weights/means/covs")
        a.setflags(write=False)
        object.__setattr__(mix, name, a)
    return mix


def rng_from_state(rng_state: Mapping[str, Any]) -> np.random.Generator:
    """A ``numpy.random.Generator`` in exactly the saved ``bit_generator.state``."""
    name = rng_state.get("bit_generator")
    bitgen_cls = getattr(np.random, str(name), None)
    if bitgen_cls is None or not isinstance(bitgen_cls, type) or not issubclass(bitgen_cls, np.random.BitGenerator):
        raise CorruptStateError(f"unknown bit generator {name!r} in the snapshot")
    bg = bitgen_cls()
    bg.state = rng_state
    return np.random.Generator(bg)


def save_snapshot(path: str, snap: Snapshot, keep_previous: bool = True) -> int:
    """Atomically write ``snap`` to ``path`` (the old file becomes ``path + ".prev"``); returns bytes written."""
    data = encode_snapshot(snap)
    atomic_write(path, data, keep_previous=f"{path}.prev" if keep_previous else None)
    return len(data)


def load_snapshot(path: str, fingerprint: str | None = None) -> Snapshot:
    """Read and verify a snapshot file.

    Raises :class:`CorruptStateError` (unreadable) or :class:`ConfigMismatchError` (written by
    another configuration, when ``fingerprint`` is given); ``FileNotFoundError`` when absent.
    """
    with os.fdopen(open_regular(path), "rb") as fh:
        data = fh.read()
    snap = decode_snapshot(data, source=str(path))
    if fingerprint is not None and snap.fingerprint != fingerprint:
        raise ConfigMismatchError(fingerprint_mismatch(str(path), snap.fingerprint, fingerprint))
    return snap


def load_latest(path: str, fingerprint: str | None = None) -> tuple[Snapshot | None, str | None, list[tuple[str, str]]]:
    """The newest usable snapshot: ``path``, else ``path + ".prev"``.

    Returns ``(snapshot or None, file it came from, problems)`` where ``problems`` holds one
    ``(file, message)`` per unreadable file (:class:`CorruptStateError`). A
    :class:`ConfigMismatchError` is raised, not skipped: resuming an older snapshot of another
    configuration would be wrong too.
    """
    problems: list[tuple[str, str]] = []
    for candidate in (path, f"{path}.prev"):
        try:
            return load_snapshot(candidate, fingerprint), candidate, problems
        except FileNotFoundError:
            continue
        except CorruptStateError as exc:
            problems.append((candidate, str(exc)))
    return None, None, problems

"""Association of a batch of angles observations to tracks: mixture gating + one global assignment.

A batch is every detection of one sensor epoch (one site, one time).  Each track that could
be seen in it brings its **predicted measurement density**
:class:`PredictedMeasurement`, the mixture ``p(z | track) = sum_k w_k N(z; z_hat_k, Pzz_k + R)``
in (az, el) rad of its propagated components (the innovation statistics of
:mod:`hpgm_ros.filters.gating`: ``z_hat_k``, ``Pzz_k`` from the component's propagated
particles; ``R = diag(sigma^2)`` of the observation).  Then:

1. **Gate** every (track, observation) pair: it is admissible when the smallest component
   ``d2_k = nu_k^T (Pzz_k + R)^-1 nu_k`` (wrapped azimuth) is within the chi-square(2)
   quantile of ``gate_probability`` (:func:`hpgm_ros.filters.gating.gate_threshold`), the
   mixture gate the single-target filter uses.
2. **Score** (natural log, densities per rad^2 of (az, el)), each against "track missed":
   observation i to track j: ``log P_D + log p(z_i | track_j) - log(1 - P_D)``;
   observation i is not from any track (a false detection or a new object): ``log(lambda_FA(z_i)
   + lambda_NT)`` (clutter density of the sensor plus the density of new objects);
   track j is missed: 0 (the reference).
3. **Assign** all at once: :func:`scipy.optimize.linear_sum_assignment` on the negated scores of
   the square ``(M + T) x (T + M)`` matrix ``[[A, D_new], [D_miss, 0]]``: ``A`` (M x T) the
   gated pair costs, ``D_new`` (M x M) the new-or-false cost of each observation on its
   diagonal, ``D_miss`` (T x T) the missed-detection cost of each track on its diagonal,
   forbidden cells a large finite cost.  The optimum is the most likely joint assignment
   (each track takes at most one observation of the batch, each observation goes to at most
   one track) under the usual independence assumptions: global nearest neighbour (GNN).

Why GNN and not JPDA or MHT.  **JPDA** updates each track with every gated observation weighted
by its marginal association probability; for an H-PGM track that is a mixture of ``M + 1``
posterior hypotheses per update (one full PGM-I/PGM-II update per gated observation and one
for the miss), a cost and a mixture growth proportional to the gate population, and close
targets coalesce (the NRHO and the butterfly of :mod:`hpgm_ros.scenarios.multi` are 0.6-0.8 deg
apart).  **MHT** defers the decisions over several batches by keeping a tree of hypotheses; it
is the optimum but each hypothesis holds a whole particle ensemble (tens of thousands of 6-D
particles per track), so even a pruned tree multiplies the cost of the filter by its breadth.
GNN keeps one hypothesis: exact when gates do not overlap, which holds once tracks converge
(arcsec-level predicted sigmas against degree-level separations).  Its weak point is the
ambiguous start: a track with one or two lines of sight predicts degrees wide, so a wrong
early pairing is possible; there the M-of-N confirmation of
:class:`hpgm_ros.tracking.tracks.TrackManager` does the work MHT would do (a wrong pairing does
not keep collecting observations and is deleted, the observations start new tracks).

Pure numpy/scipy; no randomness.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import logsumexp

from hpgm_ros.filters.gating import gate_threshold, innovation_d2
from hpgm_ros.sensors.measurements import wrap_angle

__all__ = ["PredictedMeasurement", "AssociationConfig", "Assignment", "association_scores", "assign",
           "associate"]

_LOG_2PI = math.log(2.0 * math.pi)
#: Cost of a forbidden cell (finite, so the solver always has the all-dummy solution).
_FORBIDDEN = 1.0e9


@dataclass(frozen=True)
class PredictedMeasurement:
    """A track's predicted measurement mixture at one epoch from one site (without the noise R).

    Attributes
    ----------
    weights : (K,) component weights, summing to 1.
    z_hat : (K, 2) predicted [az, el] per component, rad.
    Pzz : (K, 2, 2) spread of the predicted measurement per component, rad^2 (R is added per
        observation).
    """

    weights: np.ndarray
    z_hat: np.ndarray
    Pzz: np.ndarray

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float).reshape(-1)
        z = np.asarray(self.z_hat, dtype=float).reshape(-1, 2)
        P = np.asarray(self.Pzz, dtype=float).reshape(-1, 2, 2)
        if not (w.size == z.shape[0] == P.shape[0]) or w.size == 0:
            raise ValueError(f"PredictedMeasurement needs K weights, (K, 2) z_hat and (K, 2, 2) Pzz; got "
                             f"{w.shape}, {z.shape}, {P.shape}")
        if not (np.all(w >= 0.0) and w.sum() > 0.0 and np.all(np.isfinite(w))):
            raise ValueError("PredictedMeasurement weights must be finite, >= 0, not all 0")
        object.__setattr__(self, "weights", w / w.sum())
        object.__setattr__(self, "z_hat", z)
        object.__setattr__(self, "Pzz", P)

    @property
    def mean_elevation_rad(self) -> float:
        """Weighted mean predicted elevation, rad (to decide whether the track is above the horizon)."""
        return float(self.weights @ self.z_hat[:, 1])

    def evaluate(self, z: np.ndarray, sigma_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``log p(z_i | track)`` (per rad^2) and the smallest component d2 of M observations.

        Parameters
        ----------
        z : (M, 2) observed [az, el], rad.
        sigma_rad : (M, 2) their noise sigmas, rad.

        Returns
        -------
        log_likelihood (M,), d2_min (M,) (inf / -inf where no component is valid).
        """
        z = np.asarray(z, dtype=float).reshape(-1, 2)
        sig = np.asarray(sigma_rad, dtype=float).reshape(-1, 2)
        nu = z[:, None, :] - self.z_hat[None, :, :]                     # (M, K, 2)
        nu[..., 0] = wrap_angle(nu[..., 0])
        S = self.Pzz[None, :, :, :] + (sig[:, None, :, None] ** 2) * np.eye(2)   # (M, K, 2, 2)
        S = 0.5 * (S + np.swapaxes(S, -1, -2))
        d2 = innovation_d2(nu, S)                                        # (M, K)
        det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            log_n = -0.5 * d2 - _LOG_2PI - 0.5 * np.log(det)
            log_n = np.where(np.isfinite(d2) & (det > 0.0), log_n, -np.inf)
            log_w = np.log(self.weights)
        ll = logsumexp(log_w[None, :] + log_n, axis=1)
        return np.where(np.isfinite(ll), ll, -np.inf), d2.min(axis=1)


@dataclass(frozen=True)
class AssociationConfig:
    """Knobs of the assignment.

    Attributes
    ----------
    gate_probability : chi-square(2) gate probability of a (track, observation) pair (0.9999 ->
        d2 <= 18.4).
    detection_probability : P_D of a track that is above the horizon, in (0, 1).
    birth_density : density of observations of new objects, per rad^2 of (az, el) (added to the
        clutter density in the new-or-false column).  Small: a new object is rarer than a gated
        observation of a track, even one with a degree-wide prediction.
    """

    gate_probability: float = 0.9999
    detection_probability: float = 0.9
    birth_density: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must lie in (0, 1), got {self.gate_probability}")
        if not 0.0 < self.detection_probability < 1.0:
            raise ValueError(f"detection_probability must lie in (0, 1), got {self.detection_probability}")
        if not (math.isfinite(self.birth_density) and self.birth_density > 0.0):
            raise ValueError(f"birth_density must be positive, got {self.birth_density}")


@dataclass(frozen=True)
class Assignment:
    """Outcome of :func:`assign` for T tracks and M observations.

    Attributes
    ----------
    track_to_obs : (T,) index of the observation each track takes, -1 if missed.
    obs_to_track : (M,) index of the track each observation goes to, -1 if none (new or false).
    log_likelihood : (T, M) log p(z_i | track_j) per rad^2.
    d2 : (T, M) smallest component d2 of each pair.
    gated : (T, M) bool, pair inside the gate.
    score : total log-likelihood ratio of the chosen assignment (against "all tracks missed,
        all observations false").
    log_new : (M,) ``log(lambda_FA(z_i) + lambda_NT)``, the new-or-false log density of each
        observation (per rad^2).
    """

    track_to_obs: np.ndarray
    obs_to_track: np.ndarray
    log_likelihood: np.ndarray
    d2: np.ndarray
    gated: np.ndarray
    score: float
    log_new: np.ndarray | None = None

    def hit_log_ratio(self, track: int, p_d: float) -> float:
        """Track-score increment of track ``track`` taking its observation:
        ``log P_D + log p(z | track) - log(lambda_FA + lambda_NT)`` (Blackman's track score)."""
        i = int(self.track_to_obs[track])
        if i < 0:
            return math.log1p(-p_d)
        assert self.log_new is not None  # assign() always gives it
        return math.log(p_d) + float(self.log_likelihood[track, i]) - float(self.log_new[i])


def association_scores(predictions, z: np.ndarray, sigma_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(log_likelihood (T, M), d2 (T, M))`` of every (track, observation) pair."""
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    T, M = len(predictions), z.shape[0]
    ll = np.full((T, M), -np.inf)
    d2 = np.full((T, M), np.inf)
    for j, pm in enumerate(predictions):   # loop over tracks (a handful); vectorised over observations
        ll[j], d2[j] = pm.evaluate(z, sigma_rad)
    return ll, d2


def assign(log_likelihood: np.ndarray, d2: np.ndarray, clutter_density, cfg: AssociationConfig = AssociationConfig()
           ) -> Assignment:
    """Global assignment of M observations to T tracks (module docstring, steps 1-3).

    Parameters
    ----------
    log_likelihood, d2 : (T, M) from :func:`association_scores`.
    clutter_density : false-detection density per rad^2 of (az, el) at each observation, scalar or (M,).
    cfg : gate, P_D and birth density.
    """
    ll = np.asarray(log_likelihood, dtype=float)
    d2 = np.asarray(d2, dtype=float)
    if ll.ndim != 2 or ll.shape != d2.shape:
        raise ValueError(f"log_likelihood and d2 must be (T, M) alike, got {ll.shape}, {d2.shape}")
    T, M = ll.shape
    lam = np.broadcast_to(np.asarray(clutter_density, dtype=float), (M,))
    if np.any(~np.isfinite(lam)) or np.any(lam < 0.0):
        raise ValueError("clutter_density must be finite and >= 0")
    gated = (d2 <= gate_threshold(cfg.gate_probability)) & np.isfinite(ll)
    p_d = cfg.detection_probability
    pair = math.log(p_d) - math.log1p(-p_d) + ll                      # (T, M) vs "track missed"
    new = np.log(lam + cfg.birth_density)                              # (M,) vs nothing
    C = np.full((M + T, T + M), _FORBIDDEN)
    C[:M, :T] = np.where(gated, -pair, _FORBIDDEN).T
    C[np.arange(M), T + np.arange(M)] = -new
    C[M + np.arange(T), np.arange(T)] = 0.0
    C[M:, T:] = 0.0
    rows, cols = linear_sum_assignment(C)
    track_to_obs = np.full(T, -1, dtype=np.intp)
    obs_to_track = np.full(M, -1, dtype=np.intp)
    score = 0.0
    for r, c in zip(rows, cols, strict=True):
        if r < M and c < T:
            if not gated[c, r]:  # pragma: no cover - the dummies always beat a forbidden cell
                raise RuntimeError("assignment chose a pair outside the gate")
            track_to_obs[c], obs_to_track[r] = r, c
            score += float(pair[c, r])
        elif r < M:
            score += float(new[r])
    return Assignment(track_to_obs, obs_to_track, ll, d2, gated, score, new)


def associate(predictions, measurements, clutter_density=0.0, cfg: AssociationConfig = AssociationConfig()
              ) -> Assignment:
    """:func:`association_scores` + :func:`assign` for a batch of :class:`AnglesMeasurement`."""
    ms = tuple(measurements)
    z = np.array([m.z for m in ms], dtype=float).reshape(-1, 2)
    s = np.array([m.sigma_rad for m in ms], dtype=float).reshape(-1, 2)
    ll, d2 = association_scores(predictions, z, s)
    return assign(ll, d2, clutter_density, cfg)

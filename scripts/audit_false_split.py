#!/usr/bin/env python3
"""False and true splits of the catalog's audit on a linear-Gaussian model, filter covariance c x exact.

    python scripts/audit_false_split.py [--audits 2000] [--seed 0] [--out F.json]

A track's audit (``hpgm_ros.tracking.tracks``: the edited deleted residuals of the detections it
holds, the chi-square(2) quantile of 1 - 1e-6, the minority rule) on a linear model: ``n``
detections ``z_j = H_j x + v_j`` (whitened, ``H_j`` (2, 6) standard normal: a random geometry per
audit), a weak prior (information 1e-6 I), the exact least-squares posterior ``(x_LS, P_LS)``.  The
filter's covariance is deliberately wider (covering, widening): ``c P_LS``, its mean ``x_LS`` (as the
review's Monte Carlo) or, for ``c > 1``, ``x_LS + N(0, (c - 1) P_LS)`` (``--mean-offset``: a mean the
wider covariance covers).  Per case, the share of audits that split a track of one object (false
splits), then ``--audits`` cases with one detection 11.4 sigma off (z + (9, -7)): released exactly
it, it and own ones, own ones instead, nothing.  "before": the audit against the filter's
covariance (``residual_d2``/``edited_d2`` of ``c P_LS``); "after": against the detections' own
posterior (``detections_posterior``, then ``edited_d2``), what ``SessionTrack.audit_d2`` does now.
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np

from hpgm_ros.tracking.tracks import detections_posterior, edited_d2

LIMIT = -2.0 * math.log(1e-6)


def refused(r, H, P, exact: bool) -> set[int]:
    """The detections the audit releases (the manager's minority rule), as ``TrackManager`` would."""
    n = r.shape[0]
    held = np.ones(n, dtype=bool)
    if exact:
        r, P = detections_posterior(r, H, P, held)
    d2 = edited_d2(r, H, P, held, LIMIT, n // 3 + 1)
    bad = np.flatnonzero(d2 > LIMIT)
    return set(bad.tolist()) if 0 < bad.size <= n // 3 and n - bad.size >= 3 else set()


def case(rng, n: int, c: float, foreign: bool, offset: bool):
    H = rng.normal(size=(n, 2, 6))
    x_true = rng.normal(size=6)
    z = H @ x_true + rng.normal(size=(n, 2))
    if foreign:
        z[0] += np.array([9.0, -7.0])
    A = np.eye(6) * 1e-6 + np.einsum("nai,naj->ij", H, H)
    P = np.linalg.inv(A)
    x = P @ np.einsum("nai,na->i", H, z)
    if offset and c > 1.0:
        x = x + rng.multivariate_normal(np.zeros(6), (c - 1.0) * P)
    r = z - H @ x
    return r, H, c * P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--audits", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mean-offset", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()
    rows = []
    for n in (6, 9, 12):
        for c in (1.0, 1.25, 1.5, 2.0):
            row: dict = {"n": n, "c": c}
            for name, exact in (("before", False), ("after", True)):
                rng = np.random.default_rng([a.seed, n, int(100 * c)])   # the same cases before and after
                splits = sum(bool(refused(*case(rng, n, c, False, a.mean_offset), exact)) for _ in range(a.audits))
                rng = np.random.default_rng([a.seed, n, int(100 * c), 1])
                out = {"exactly_it": 0, "it_and_own": 0, "own_instead": 0, "nothing": 0}
                for _ in range(a.audits):
                    got = refused(*case(rng, n, c, True, a.mean_offset), exact)
                    key = ("nothing" if not got else "exactly_it" if got == {0} else
                           "it_and_own" if 0 in got else "own_instead")
                    out[key] += 1
                row[name] = {"false_split_rate": splits / a.audits, "foreign": out}
            rows.append(row)
            print(f"n={n:2d} c={c:4.2f}  false splits before {row['before']['false_split_rate']:.4f} after "
                  f"{row['after']['false_split_rate']:.4f}   foreign released exactly: before "
                  f"{row['before']['foreign']['exactly_it']}, after {row['after']['foreign']['exactly_it']} of "
                  f"{a.audits} (after: +own {row['after']['foreign']['it_and_own']}, own instead "
                  f"{row['after']['foreign']['own_instead']}, nothing {row['after']['foreign']['nothing']})",
                  flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"audits": a.audits, "seed": a.seed, "mean_offset": a.mean_offset, "limit": LIMIT,
                       "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()

"""Vectorised Metropolis-Hastings over many parallel chains, and effective sample sizes.

The PGM-II update (paper Algorithm 2, Eqs. 12-15) runs hundreds of chains per prior component.
Here every chain advances in the same numpy expression: one call of the proposal and of the
target per step for all chains at once.

Two kernels are offered and may be mixed within one run:

* **independence** moves: a proposal ``q`` that does not depend on the current state
  (:mod:`hpgm_ros.filters.los` builds one that is nearly the exact posterior, so almost every move
  is accepted and consecutive samples are nearly independent);
* **random-walk** moves: Gaussian steps with covariance ``scale^2 * Sigma``; ``scale`` adapts
  during burn-in (Robbins-Monro on log scale) towards a target acceptance rate (default 0.25, in
  the 10-40 % band the paper recommends).  With a near-exact independence proposal these moves
  add local exploration; with a poor one they carry the mixing.

Every proposal's importance log-weight ``log target - log q`` is kept so that the component
evidence can be estimated by importance sampling (see :func:`hpgm_ros.filters.pgm2.log_evidence_is`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["MCMCResult", "run_chains", "effective_sample_size"]

ProposalSampler = Callable[[int, np.random.Generator], "tuple[np.ndarray, np.ndarray]"]
LogDensity = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class MCMCResult:
    """Output of :func:`run_chains`.

    Attributes
    ----------
    samples : (n_kept, d) states after burn-in and thinning, chain-major order
        (all chains' first kept states, then the second, ...).
    chains : (n_chains, n_kept_per_chain, d) the same samples per chain (for ESS).
    log_target : (n_kept,) log target at the kept samples.
    acceptance_rate : float, over the post-burn-in moves of all chains.
    acceptance_independence, acceptance_random_walk : float or nan, per kernel.
    rw_scale : float, final random-walk scale.
    is_log_weights : (n_proposals,) log(target / q) of every independence proposal (and the
        initial draws), for importance-sampling evidence estimates.
    ess : float, effective sample size (minimum over coordinates).
    """

    samples: np.ndarray
    chains: np.ndarray
    log_target: np.ndarray
    acceptance_rate: float
    acceptance_independence: float
    acceptance_random_walk: float
    rw_scale: float
    is_log_weights: np.ndarray
    ess: float


def run_chains(
    log_target: LogDensity,
    propose: ProposalSampler,
    log_q: LogDensity,
    *,
    n_chains: int,
    n_keep: int,
    rng: np.random.Generator,
    burn_in: int = 5,
    thin: int = 2,
    rw_fraction: float = 0.0,
    rw_cov: np.ndarray | None = None,
    rw_scale: float = 0.5,
    target_acceptance: float = 0.25,
) -> MCMCResult:
    """Run ``n_chains`` Metropolis-Hastings chains in lock step.

    Parameters
    ----------
    log_target : x (n, d) -> (n,) log of the (unnormalised) target; -inf outside its support.
    propose : (n, rng) -> (x (n, d), log q (n,)) independence proposal draws.
    log_q : x (n, d) -> (n,) proposal log density (needed for the MH ratio of random-walk
        moves' partner states only through ``propose``'s values; used to score the initial states).
    n_chains : number of parallel chains (hundreds recommended).
    n_keep : number of samples to return (rounded up to a multiple of n_chains).
    burn_in : steps discarded at the start of every chain.
    thin : keep every ``thin``-th state after burn-in.
    rw_fraction : probability that a step is a random-walk move instead of an independence move
        (the same kind of move for all chains in one step).
    rw_cov : (d, d) random-walk proposal covariance (defaults to the covariance of the initial
        draws); steps are ``rw_scale * chol(rw_cov) @ N(0, I)``.

    Returns
    -------
    MCMCResult
    """
    if n_chains < 1 or n_keep < 1:
        raise ValueError("n_chains and n_keep must be positive")
    if burn_in < 0 or thin < 1:
        raise ValueError("burn_in must be >= 0 and thin >= 1")
    if not 0.0 <= rw_fraction <= 1.0:
        raise ValueError("rw_fraction must lie in [0, 1]")
    per_chain = -(-n_keep // n_chains)
    n_steps = burn_in + thin * per_chain

    x, lq = propose(n_chains, rng)
    lt = log_target(x)
    lw = lt - lq
    d = x.shape[1]
    is_weights = [lw.copy()]

    if rw_fraction > 0.0:
        cov = np.cov(x, rowvar=False) if rw_cov is None else np.asarray(rw_cov, dtype=float)
        rw_chol = np.linalg.cholesky(cov + 1e-12 * np.diag(np.diag(cov)) + 1e-300 * np.eye(d))
    log_scale = float(np.log(rw_scale))

    kept = np.empty((per_chain, n_chains, d))
    kept_lt = np.empty((per_chain, n_chains))
    acc_ind = [0, 0]
    acc_rw = [0, 0]
    k = 0
    for step in range(n_steps):
        post_burn = step >= burn_in
        if rw_fraction > 0.0 and rng.random() < rw_fraction:
            xp = x + np.exp(log_scale) * (rng.standard_normal((n_chains, d)) @ rw_chol.T)
            ltp = log_target(xp)
            log_alpha = ltp - lt
            accept = np.log(rng.random(n_chains)) < log_alpha
            if accept.any():
                x = np.where(accept[:, None], xp, x)
                lt = np.where(accept, ltp, lt)
                # the current state's importance weight is only needed for independence moves
                lw = np.where(accept, ltp - log_q(np.where(accept[:, None], xp, x)), lw)
            rate = float(accept.mean())
            if not post_burn:
                log_scale += (rate - target_acceptance) / np.sqrt(step + 1.0)
            else:
                acc_rw[0] += int(accept.sum())
                acc_rw[1] += n_chains
        else:
            xp, lqp = propose(n_chains, rng)
            ltp = log_target(xp)
            lwp = ltp - lqp
            is_weights.append(lwp)
            with np.errstate(invalid="ignore"):
                log_alpha = lwp - lw
            log_alpha = np.where(np.isnan(log_alpha), np.where(np.isfinite(lwp), 0.0, -np.inf), log_alpha)
            accept = np.log(rng.random(n_chains)) < log_alpha
            x = np.where(accept[:, None], xp, x)
            lt = np.where(accept, ltp, lt)
            lw = np.where(accept, lwp, lw)
            if post_burn:
                acc_ind[0] += int(accept.sum())
                acc_ind[1] += n_chains
        if post_burn and (step - burn_in) % thin == thin - 1:
            kept[k] = x
            kept_lt[k] = lt
            k += 1

    chains = np.transpose(kept, (1, 0, 2))
    samples = kept.reshape(-1, d)
    a_ind = acc_ind[0] / acc_ind[1] if acc_ind[1] else float("nan")
    a_rw = acc_rw[0] / acc_rw[1] if acc_rw[1] else float("nan")
    total = acc_ind[1] + acc_rw[1]
    rate = (acc_ind[0] + acc_rw[0]) / total if total else float("nan")
    return MCMCResult(
        samples=samples,
        chains=chains,
        log_target=kept_lt.reshape(-1),
        acceptance_rate=float(rate),
        acceptance_independence=float(a_ind),
        acceptance_random_walk=float(a_rw),
        rw_scale=float(np.exp(log_scale)),
        is_log_weights=np.concatenate(is_weights),
        ess=effective_sample_size(chains),
    )


def effective_sample_size(chains: np.ndarray) -> float:
    """Multi-chain effective sample size, minimum over coordinates.

    Uses the between/within-chain variance form of the autocorrelation (Gelman et al., BDA3,
    section 11.5) with Geyer's initial-positive-sequence truncation on pairs of lags.

    Parameters
    ----------
    chains : (m, n, d) m chains of n draws of d coordinates (or (m, n)).

    Returns
    -------
    float, between 0 and m * n (capped at m * n).
    """
    c = np.asarray(chains, dtype=float)
    if c.ndim == 2:
        c = c[:, :, None]
    m, n, d = c.shape
    if n < 2:
        # one draw per chain: chains are independent, ESS = number of chains
        return float(m)
    x = c - c.mean(axis=1, keepdims=True)
    # autocovariance per chain, lag 0..n-1, via FFT
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(x, n=nfft, axis=1)
    acov = np.fft.irfft(f * np.conj(f), n=nfft, axis=1)[:, :n, :] / n  # (m, n, d)
    chain_var = acov[:, 0, :] * n / (n - 1.0)
    W = chain_var.mean(axis=0)
    means = c.mean(axis=1)
    B_over_n = means.var(axis=0, ddof=1) if m > 1 else np.zeros(d)
    var_plus = (n - 1.0) / n * W + B_over_n
    out = []
    for j in range(d):
        if var_plus[j] <= 0 or not np.isfinite(var_plus[j]):
            out.append(1.0)  # every draw identical: one effective sample
            continue
        rho = 1.0 - (W[j] - acov[:, :, j].mean(axis=0)) / var_plus[j]
        rho[0] = 1.0
        # Geyer: sum pairs while positive
        s = 0.0
        t = 0
        while t + 1 < n:
            pair = rho[t] + rho[t + 1]
            if pair < 0:
                break
            s += pair
            t += 2
        tau = max(-1.0 + 2.0 * s, 1.0 / np.log10(max(m * n, 10)))
        out.append(float(min(m * n / tau, m * n)))
    return float(min(out))

"""Filter algorithms: Gaussian mixtures, clustering, priors, MCMC, the PGM-I/PGM-II updates, gating,
the filter driver and the per-update metrics of an estimate.

Imports only :mod:`hpgm_ros.astro` and :mod:`hpgm_ros.sensors`.
"""

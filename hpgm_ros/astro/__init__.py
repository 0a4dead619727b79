"""Astrodynamics kernels: constants, CR3BP dynamics and batch propagation, periodic orbits, frames.

Imports nothing else of hpgm_ros (test/test_core_purity.py checks the layer rules).
"""

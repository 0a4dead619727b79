"""Tracking runtime: custody, persistence (journal, snapshots) and the tracking session.

Imports only :mod:`hpgm_ros.astro`, :mod:`hpgm_ros.sensors` and :mod:`hpgm_ros.filters`.
"""

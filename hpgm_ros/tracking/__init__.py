"""Tracking runtime: the tracking session (session.py), custody, refusal reasons, persistence
(journal and snapshot formats in the persistence package; the Store interface in store.py).

Imports only :mod:`hpgm_ros.astro`, :mod:`hpgm_ros.sensors` and :mod:`hpgm_ros.filters`.
"""

"""The paper's scenarios (truth trajectories, sites, observation schedules).

Imports only :mod:`hpgm_ros.astro` and :mod:`hpgm_ros.sensors`.
"""

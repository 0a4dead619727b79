"""Sensor models: the angles measurement model and its Jacobian, characteristic quantities, the telescope
(visibility, schedules, noisy observations).

Imports only :mod:`hpgm_ros.astro`.
"""

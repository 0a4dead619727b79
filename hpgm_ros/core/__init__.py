"""Pure Python/numpy core of hpgm_ros: dynamics, frames, measurements, scenarios, filters.

Nothing under this package imports rclpy (a test asserts it).
"""

"""hpgm_ros: cislunar angles-only tracking with the Hybrid Particle Gaussian Mixture filter.

``hpgm_ros.core`` is the pure numpy/scipy filter and world model (no rclpy);
``hpgm_ros.nodes`` holds the thin ROS 2 adapters; ``python -m hpgm_ros`` is the CLI.
"""
__version__ = "0.1.0"

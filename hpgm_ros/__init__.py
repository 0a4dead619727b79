"""hpgm_ros: cislunar angles-only tracking with the Hybrid Particle Gaussian Mixture filter.

The core layers (``astro``, ``sensors``, ``filters``, ``scenarios``, ``tracking``, ``analysis``) are pure
numpy/scipy (no rclpy);
``hpgm_ros.nodes`` holds the thin ROS 2 adapters; ``python -m hpgm_ros`` is the CLI.
"""
__version__ = "0.1.0"

"""Studies and reporting: the Cramer-Rao bound, the offline experiment, the section-5 reproduction, plots.

May import every core layer (astro, sensors, filters, tracking, scenarios); never rclpy.
"""

# Parameters for the 'nrho' paper scenario, keyed by node name (ros2 run hpgm_ros <exe>
# --ros-args --params-file $(ros2 pkg prefix hpgm_ros)/share/hpgm_ros/config/nrho.yaml).
# Initial version: the nodes' full parameter sets are added with the nodes.
telescope_sim:
  ros__parameters:
    scenario: nrho
    seed: 1
    noise_arcsec: 1.5
tracker:
  ros__parameters:
    scenario: nrho
    seed: 1
    noise_arcsec: 1.5
characteristics:
  ros__parameters:
    scenario: nrho

# Parameters for the 'l2' paper scenario -- Example 2: L2 approach trajectory, daily observations with a ~5-day gap.
# Keyed by node name; pass to each executable:
#   ros2 run hpgm_ros <exe> --ros-args --params-file $(ros2 pkg prefix hpgm_ros)/share/hpgm_ros/config/l2.yaml
#   python -m hpgm_ros <exe> --ros-args --params-file config/l2.yaml
# Under a namespace (one chain per target) the keys still match: rclpy matches the node name,
# or use '/**:' to apply a block to every node. Every parameter, unit and default: docs/NODES.md.
# The site and epoch must agree between the three nodes (they are the same defaults here).
telescope_sim:
  ros__parameters:
    scenario: l2
    seed: 1
    noise_arcsec: 1.5             # 1-sigma per angle, arcsec
    time_scale: 1.0e6               # simulated s per wall s
    publish_truth: true           # hpgm/truth for NEES / HPD (evaluation only)
    start_delay_s: 1.0            # s
    min_subscribers: 1            # wait for the tracker before the first observation
    max_observations: 0           # 0 = all
    site_lat_deg: 30.618963       # College Station, TX (WGS-84)
    site_lon_deg: -96.339214
    site_height_m: 103.8
    site_frame_id: college_station_enu
    epoch_utc: "2024-05-03T02:41:15+00:00"
    moon_plane_tilt_deg: 0.0
characteristics:
  ros__parameters:
    regime: l2_approach
    quantities: [range, rates, energy, jacobi]
    margin: 0.1                   # widening, fraction of each band's width per side
    rel_floor: 0.001              # smallest half-width / |centre|
    step_s: 600.0                 # truth grid, s
    site_lat_deg: 30.618963
    site_lon_deg: -96.339214
    site_height_m: 103.8
    site_frame_id: college_station_enu
    epoch_utc: "2024-05-03T02:41:15+00:00"
    moon_plane_tilt_deg: 0.0
tracker:
  ros__parameters:
    filter:                       # every FilterConfig setting (docs/NODES.md, "Filter parameters")
      method: hpgm-refine          # H-PGM refined over the observation history (at the CRLB); hpgm = the paper's
      n_particles: 20000
      n_pgm2: 2                     # n_k: PGM-II updates, then PGM-I
      n_components: 20                # 6 (the authors) loses custody after the day-long gaps here (README)
      min_points: 20
      pgm1:
        variant: enkf
        posterior: transform     # PGM-I posterior particles: transform (default) or resample
      pgm2:
        mcmc:
          n_chains: 200                   # MCMC chains per PGM-II component
          burn_in: 5
      prior_position_km: 550000.0   # uniform prior box half-widths (ECI)
      prior_velocity_km_s: 100.0
      fuse: [range]                 # fused once after the first update; [] = none
      fuse_order: after
      gate_probability: 0.9999      # innovation gate of PGM-I: chi2(2) d2 > 18.42 refused; 0 = off
    seed: 1
    reorder_delay_s: 0.0          # wall s an observation waits for earlier epochs
    observation_depth: 5000       # history of hpgm/observations + hpgm/truth: the largest burst held (Fast DDS max 5000)
    reset_on_time_jump_s: 0.0     # 0 = reject older observations; > 0: restart on a jump back (exact repeats are duplicates)
    custody_loss_streak: 3        # consecutive gated/faulty observations -> custody lost, re-init (0 = never)
    duplicate_tolerance_s: 0.001  # an epoch already fused (or a refused one repeated) is a duplicate, s
    sigma_min_arcsec: 0.001       # accepted observation sigmas, arcsec
    sigma_max_arcsec: 3600.0
    epoch_window_s: 1.0e9         # largest |epoch - epoch_utc| accepted, s (refuses unset stamps)
    max_gap_s: 2.592e6            # largest estimate-to-observation time, s (30 days); 0 = no limit
    truth_wait_s: 0.5
    metrics_samples: 5000
    marker_km_per_unit: 1000.0    # rviz: 1 unit = 1000 km
    marker_sigma: 3.0
    site_lat_deg: 30.618963
    site_lon_deg: -96.339214
    site_height_m: 103.8
    site_frame_id: college_station_enu
    epoch_utc: "2024-05-03T02:41:15+00:00"
    moon_plane_tilt_deg: 0.0

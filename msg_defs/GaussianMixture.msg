# The full Gaussian-mixture posterior: K components with weights, means and covariances.
# Carrier: sensor_msgs/PointCloud2, one row (point) per component (see msg_defs/README.md).
# Topic /hpgm/posterior/mixture (reliable, transient_local, depth 1).
# Python: hpgm_ros.msg.MixtureMsg (weights (K,), means (K, 6), covs (K, 6, 6)).

uint8 SCHEMA_VERSION=1

# stamp: epoch of the mixture (s). frame_id: filter frame, Earth-centred inertial ("eci").
std_msgs/Header header

float64[] weights   # K component weights (dimensionless), >= 0, summing to 1 (within 1e-9 relative)
# K x 6 component means [x, y, z (km), vx, vy, vz (km/s)], ECI, row-major (6 per component)
float64[] means
# K x 21 component covariances of [x, y, z, vx, vy, vz], ECI: each the row-major upper
# triangle (0,0) (0,1) .. (0,5) (1,1) .. (5,5) of a symmetric PSD 6x6 matrix; units km^2,
# km^2/s (position-velocity), km^2/s^2
float64[] covs

# Posterior mean and covariance, plus what a person reads with `ros2 topic echo`.
# Carrier: diagnostic_msgs/DiagnosticArray, one DiagnosticStatus named "hpgm/PosteriorSummary".
# Topic /hpgm/posterior (reliable, transient_local, depth 1).

uint8 SCHEMA_VERSION=1

# stamp: epoch of the estimate (s). frame_id: filter frame of mean/covariance: Earth-centred
#        inertial, "eci" (axes of hpgm_ros.core.frames).
std_msgs/Header header

string stage                      # filter stage: prior | pgm2 | pgm1 | enkf | ukf | kf_buffer | kf_iod | ...
uint32 update_index               # measurement updates so far (0 = prior, before any update)
uint32 n_components               # number of Gaussian-mixture components K, >= 1
float64 entropy                   # differential entropy of the posterior, nats (state in km, km/s)

float64[3] mean_position_km       # posterior mean position, km, ECI (header.frame_id)
float64[3] mean_velocity_km_s     # posterior mean velocity, km/s, ECI

string enu_frame_id               # site frame whose East-North-Up axes the two sigmas below use
float64[3] sigma_position_enu_km  # position std devs along (E, N, U) of enu_frame_id, km
float64[3] sigma_velocity_enu_m_s # inertial-velocity std devs along (E, N, U), m/s (note: m/s)

# 6x6 covariance of [x, y, z, vx, vy, vz], ECI, row-major, symmetric PSD; units km^2 (position
# block), km^2/s (position-velocity cross block), km^2/s^2 (velocity block).
float64[36] covariance

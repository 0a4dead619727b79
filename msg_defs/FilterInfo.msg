# Per-update diagnostics of the filter.
# Carrier: diagnostic_msgs/DiagnosticArray, one DiagnosticStatus named "hpgm/FilterInfo".
# Topic /hpgm/posterior/info (reliable, transient_local, depth 1).

uint8 SCHEMA_VERSION=1

# stamp: epoch of the update (s). frame_id: filter frame ("eci").
std_msgs/Header header

string stage              # filter stage: prior | pgm2 | pgm1 | enkf | ukf | kf_buffer | kf_iod | ...
uint32 update_index       # measurement updates so far
uint32 n_components       # Gaussian-mixture components K, >= 1
float64 entropy           # differential entropy, nats (state in km, km/s)
float64 ess               # effective sample size of the particle weights, in particles; NaN: not computed
float64 mcmc_acceptance   # MCMC acceptance rate (dimensionless), in [0, 1]; NaN when the stage runs no MCMC
float64 nees              # normalised estimation error squared vs the truth (dimensionless); NaN: truth unknown
float64 truth_hpd_level   # posterior mass (dimensionless) of the HPD region whose boundary passes through the truth, [0, 1]; NaN: truth unknown
float64 runtime_s         # wall-clock time of this step, s
uint32 n_obs_accepted     # observations accepted so far
uint32 n_obs_rejected     # observations rejected so far (gated, out of order, invalid)

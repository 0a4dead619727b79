# One track of the catalog (an element of TrackList.tracks).

uint8 SCHEMA_VERSION=1

string track_id                   # the track's UUID, RFC 4122 canonical text (version 4)
string status                     # tentative | confirmed
float64 epoch_s                   # UTC epoch of the estimate, Unix s; NaN: no estimate yet
float64 last_update_s             # UTC epoch of the last observation associated, Unix s
uint32 n_associated               # observations associated so far (its birth included)
uint32 update_index               # measurement updates of the track's filter
float64 score                     # track score: log-likelihood ratio target vs false detections, nats
string stage                      # filter stage of the estimate: pgm2 | pgm1 | prior (no estimate)
float64[3] mean_position_km       # ECI position of the mean, km; NaN without an estimate
float64[3] mean_velocity_km_s     # ECI velocity of the mean, km/s; NaN without an estimate
string enu_frame_id               # site frame whose East-North-Up axes the sigmas use
float64[3] sigma_position_enu_km  # position standard deviations along E, N, U, km; NaN without an estimate
float64[3] sigma_velocity_enu_m_s # inertial-velocity standard deviations along E, N, U, m/s; NaN without one

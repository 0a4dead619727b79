# One angles-only observation of the target from a ground site: azimuth/elevation, or (schema
# version 2, field angles) astrometric right ascension/declination.
# Carrier: diagnostic_msgs/DiagnosticArray, one DiagnosticStatus named "hpgm/AnglesObservation"
# (see msg_defs/README.md). Topic /hpgm/observations.

uint8 SCHEMA_VERSION=2

# stamp: observation epoch (s since the clock origin; sim time when use_sim_time). The tracker
#        orders observations by this epoch, not by arrival.
# frame_id: the site's topocentric East-North-Up frame (right-handed E, N, U), e.g.
#        "college_station_enu"; az/el below are angles in this frame.
std_msgs/Header header

string sensor_id          # telescope / sensor identifier (free text, may be empty)

float64 az_rad            # azimuth, rad, from North toward East, in [0, 2 pi]; site ENU frame
float64 el_rad            # elevation above the local horizontal plane, rad, in [-pi/2, pi/2]
float64 sigma_az_rad      # 1-sigma noise of the azimuth angle itself (not az*cos(el)), rad, > 0
float64 sigma_el_rad      # 1-sigma noise of the elevation, rad, > 0

float64 site_lat_deg      # site geodetic latitude, deg, WGS-84, in [-90, 90]
float64 site_lon_deg      # site longitude, deg, east positive, WGS-84
float64 site_height_m     # site height above the WGS-84 ellipsoid, m

# angles: which pair az_rad/el_rad hold (schema version 2; version-1 carriers lack it and mean
#        "azel"): "azel" = azimuth/elevation in the site ENU frame (refraction removed);
#        "radec" = astrometric right ascension (rad, [0, 2 pi], in az_rad) and declination (rad,
#        [-pi/2, pi/2], in el_rad) on ICRF/GCRS axes, light-time corrected, sigmas of RA and Dec.
string angles             # angle pair: "azel" or "radec" (no unit; frame as described above)

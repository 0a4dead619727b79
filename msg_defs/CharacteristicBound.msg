# Bounds on one characteristic quantity (an element of CharacteristicBounds.bounds).

uint8 SCHEMA_VERSION=1

# quantity, one of:
#   range   topocentric range from the site, unit "km", 1 value, frame = site ENU frame
#   rates   angular rates (d az/dt, d el/dt) as the site sees them, unit "rad/s", 2 values,
#           frame = site ENU frame (rotating with the Earth)
#   energy  pseudo-potential energy U* of the CR3BP, unit "nd" (nondimensional), 1 value,
#           frame = "synodic"
#   jacobi  Jacobi constant of the CR3BP, unit "nd", 1 value, frame = "synodic"
string quantity
float64[] lower      # lower bounds, elementwise, in `unit`; -inf allowed (one-sided), never NaN
float64[] upper      # upper bounds, elementwise, in `unit`; +inf allowed; lower <= upper
string unit          # exactly the unit listed for the quantity above
string frame         # frame the quantity is expressed in (see above)

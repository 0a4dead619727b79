# Characteristic bounds (range, angular rates, energy, Jacobi constant) fused by the tracker.
# Carrier: diagnostic_msgs/DiagnosticArray, one DiagnosticStatus per quantity, named
# "hpgm/CharacteristicBounds/<quantity>". Topic /hpgm/characteristics (reliable,
# transient_local, depth 1).

uint8 SCHEMA_VERSION=1

# stamp: epoch the bounds refer to (s). frame_id: the site frame they were computed for.
std_msgs/Header header

CharacteristicBound[] bounds   # at least one; each quantity at most once

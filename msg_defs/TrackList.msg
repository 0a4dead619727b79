# Every live track of the catalog node.
# Carrier: diagnostic_msgs/DiagnosticArray: a first DiagnosticStatus named "hpgm/TrackList"
# (key schema_version only), then one per track named "hpgm/TrackList/<track_id>".
# Topic /hpgm/tracks (reliable, transient_local, depth 1).

uint8 SCHEMA_VERSION=1

# stamp: epoch of the last processed batch (s). frame_id: filter frame ("eci").
std_msgs/Header header

TrackSummary[] tracks   # live tracks in creation order; may be empty

"""MCAP recordings of what flows through a station, and their replay onto Zenoh.

`format` (topic names, the raw-payload channels, segment files), `foxglove_msgs` (Firefleet
messages -> Foxglove well-known schemas), `recorder` (`StationRecorder`: a bounded queue to
one writer thread), `replay` (`firefleet replay FILE`). docs/recordings.md says what each
channel is and how to open a file in Foxglove.
"""

"""The real arm's hardware: the Arduino serial bridge and the OptiTrack NatNet reader, each with its twin."""

"""The embedded synthetic driving world: procedural roads, signalised intersections, an IDM-like expert,
and rendered front-camera frames."""

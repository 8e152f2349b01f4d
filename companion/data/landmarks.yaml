# Default landmark layout (docs/photogrammetry.md, "Layout study"): three painted discs
# 15 m across beyond the touchdown point of a runway heading north, positions in the
# touchdown frame (north, east, down m about the touchdown point).
landmarks:
  R: {position_m: [100.0, -30.0, 0.0], diameter_m: 15.0, color: red}
  G: {position_m: [100.0, 30.0, 0.0], diameter_m: 15.0, color: green}
  B: {position_m: [200.0, 0.0, 0.0], diameter_m: 15.0, color: blue}

"""The virtual test rig: speckle, deformation, stereo rendering, rig faults, scenarios."""

"""The virtual test rig: speckle, deformation, stereo rendering, rig faults, scenarios.

Modules (import what you need; nothing heavy is imported here):

- ``speckle``: ``SpecklePattern``, ``render_speckle``, ``pattern_quality`` (2D, pixels)
- ``deformation``: 2D displacement functions and 3D fields (``RigidMotion``, ``UniformStrain``,
  ``GaussianBulge``, ``TensionField``, ``Combined``)
- ``rig``: ``default_rig``; ``surfaces``: ``Plate``, ``Cylinder``
- ``specimen``: ``Specimen``, ``render_specimen_view`` (ray-surface intersection per sample)
- ``targets``: chessboard, ChArUco and circle-grid targets, ``render_target_view``,
  ``random_target_poses``
- ``faults``: ``bump_camera``, ``defocus``, ``Lighting``
- ``scenarios``: ``SCENARIOS``, ``write_scenario`` (what ``stereo-dic make-bag`` runs)
- ``truth``: ``GroundTruth``, ``load_truth``; ``verify``: ``phase_correlation_shift``
"""

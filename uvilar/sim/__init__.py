"""The simulator: drives through real maps with rendered camera images (``uvilar datasets simulate``).

Stages, one module each: :mod:`~uvilar.sim.rigs` (camera rigs from real calibration),
:mod:`~uvilar.sim.roads` (road graph, routes, the drive), :mod:`~uvilar.sim.world` (the
map as the world has it: changed, textured, extruded), :mod:`~uvilar.sim.camera` (the
camera model and renderer) and :mod:`~uvilar.sim.simulate` (drives → a sample set).

:mod:`~uvilar.sim.synthetic` is the small flat-shaded variant on the same camera model: a random
painted road world with no data on disk, for smoke tests, learning tests, the model benchmark
and ``uvilar train --data synthetic:N``.
"""

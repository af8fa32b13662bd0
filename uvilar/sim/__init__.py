"""The simulator: drives through real maps with rendered camera images (``uvilar datasets simulate``).

Stages, one module each: :mod:`~uvilar.sim.rigs` (camera rigs from real calibration),
:mod:`~uvilar.sim.roads` (road graph, routes, the drive), :mod:`~uvilar.sim.world` (the
map as the world has it: changed, textured, extruded), :mod:`~uvilar.sim.render` (the
camera model and renderer) and :mod:`~uvilar.sim.simulate` (drives → a sample set).
"""

"""uvilar: map-based visual localization for autonomous driving.

OpenStreetMap and HD maps become multi-channel tile stores (zarr v3); nuScenes, KITTI and
simulated frames become reproducible localization samples; the U-ViLAR model trains and
infers over them as a plugin.
"""

__version__ = "0.1.0"

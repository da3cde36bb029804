"""Dense MVS stage: CUDA PatchMatch (pycolmap) or a hand-written CPU plane sweep, COLMAP
``stereo_fusion``, dense depth labels through the shared projector, LiDAR roof check.
The entry point is :func:`uavid3d.mvs.stage.main` with presets :data:`uavid3d.mvs.stage.CONFS`.
"""

from .stage import CONFS, cuda_available, main, resolve_conf

__all__ = ["CONFS", "main", "resolve_conf", "cuda_available"]

"""Benchmark harnesses and synthetic checks: the top layer, which may import anything (the
synthetic world included), so that no builder, method, benchmark or loader module has to.

* :mod:`uavid3d.perf.core` -- the benchmark registry, :func:`benchmark`, :func:`run`, timers.
* :mod:`uavid3d.perf.projector`, :mod:`uavid3d.perf.scaling`, :mod:`uavid3d.perf.loader`,
  :mod:`uavid3d.perf.video` -- the ``uavid3d perf`` benchmarks (projector, tandepth,
  tandepth-flat-urban, loader, video: the frames stage on a 4K clip);
  :mod:`uavid3d.perf.mvs` (dense: the CPU plane sweep per frame; fusion),
  :mod:`uavid3d.perf.evaluation` (the demo's evaluation phase, now vs when issue 17 was filed),
  :mod:`uavid3d.perf.matching` (SfM's exact SIFT matcher vs pycolmap's).
* :mod:`uavid3d.perf.mvs_check` -- dense-stage figures on a synthetic preset
  (``uavid3d check mvs``); :mod:`uavid3d.perf.compare` -- a built scene vs its ground truth
  (``uavid3d check build``).
"""

from .core import benchmark, median_cpu_ms, median_ms, run

__all__ = ["benchmark", "run", "median_ms", "median_cpu_ms"]

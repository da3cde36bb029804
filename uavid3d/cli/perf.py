"""Commands: perf. (Transitional: the parser still lives in ``uavid3d.perf``.)"""

from ..perf import register  # noqa: F401

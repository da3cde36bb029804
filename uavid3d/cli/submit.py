"""Commands: submit. (Transitional: the parser still lives in ``uavid3d.bench.submission``.)"""

from ..bench.submission import register  # noqa: F401

"""Commands: demo. (Transitional: the parser still lives in ``uavid3d.demo``.)"""

from ..demo import register  # noqa: F401

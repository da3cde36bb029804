"""Commands: gdem. (Transitional: the parser still lives in ``uavid3d.gdem``.)"""

from ..gdem import register  # noqa: F401

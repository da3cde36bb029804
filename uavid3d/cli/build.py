"""Commands: build, recipes. (Transitional: the parser still lives in ``uavid3d.builder.cli``.)"""

from ..builder.cli import register  # noqa: F401

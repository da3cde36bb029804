"""Commands: synth. (Transitional: the parser still lives in ``uavid3d.synth.cli``.)"""

from ..synth.cli import register  # noqa: F401

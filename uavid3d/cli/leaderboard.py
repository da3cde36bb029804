"""Commands: leaderboard. (Transitional: the parser still lives in ``uavid3d.bench.leaderboard``.)"""

from ..bench.leaderboard import register  # noqa: F401

"""The benchmark side: submission validation and scoring (:mod:`uavid3d.bench.submission`)
and the leaderboard (:mod:`uavid3d.bench.leaderboard`). Submodules are imported on use, so the
CLI registration stays light."""

"""The benchmark: scoring scale recovery with the protocol (:mod:`uavid3d.bench.evaluate`),
the fixed calibration (:mod:`uavid3d.bench.calibrate`), submission validation and scoring
(:mod:`uavid3d.bench.submission`, with its format and readers in ``submission_format`` and
``submission_io``) and the leaderboard (:mod:`uavid3d.bench.leaderboard`, drawn by
``leaderboard_render``). What it knows about a method (offline, needs tiles, needs a
calibration, fallback) it reads from the scaling registry (:func:`uavid3d.scaling.method_info`).
Submodules are imported on use, so the CLI registration stays light."""

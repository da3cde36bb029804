"""The dataset builder (hloc style): one module per stage, each with a typed
``main(conf, inputs..., out, overwrite=False) -> Path`` and named presets (``confs``), chained
by :mod:`uavid3d.build.pipeline`.

Stages: :mod:`~uavid3d.build.frames` -> :mod:`~uavid3d.build.sfm` ->
:mod:`~uavid3d.build.georeg` -> :mod:`~uavid3d.build.sparse` -> :mod:`~uavid3d.build.publish`.
Recipes: :mod:`~uavid3d.build.recipe`; executors: :mod:`~uavid3d.build.executor`; scene
proposals: :mod:`~uavid3d.build.proposal`; commands: :mod:`~uavid3d.build.cli`.
"""

from .pipeline import STAGES, BuildResult, register_stage, run_build
from .recipe import Recipe, RecipeError, check_inputs, load_recipe

__all__ = ["STAGES", "BuildResult", "Recipe", "RecipeError", "check_inputs", "load_recipe",
           "register_stage", "run_build"]  # fmt: skip

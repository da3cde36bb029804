"""The dataset builder (hloc style): one module per stage, each with a typed
``main(conf, inputs..., out, overwrite=False) -> Path`` and named presets (``confs``), chained
by :mod:`uavid3d.builder.pipeline`.

Stages: :mod:`~uavid3d.builder.frames` -> :mod:`~uavid3d.builder.sfm` ->
:mod:`~uavid3d.builder.georeg` -> :mod:`~uavid3d.builder.sparse` -> :mod:`~uavid3d.builder.publish`.
Recipes: :mod:`~uavid3d.builder.recipe`; executors: :mod:`~uavid3d.builder.executor`; scene
proposals: :mod:`~uavid3d.builder.proposal`; commands: :mod:`~uavid3d.builder.cli`.
"""

from .pipeline import STAGES, BuildResult, register_stage, run_build
from .recipe import Recipe, RecipeError, check_inputs, load_recipe

__all__ = ["STAGES", "BuildResult", "Recipe", "RecipeError", "check_inputs", "load_recipe",
           "register_stage", "run_build"]  # fmt: skip

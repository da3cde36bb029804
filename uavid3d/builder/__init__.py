"""The dataset builder (hloc style): one module per stage, each with a typed
``main(conf, inputs..., out, overwrite=False) -> Path`` and named presets (``confs``), chained
by :mod:`uavid3d.builder.pipeline`.

Stages: :mod:`~uavid3d.builder.frames` -> :mod:`~uavid3d.builder.sfm` ->
:mod:`~uavid3d.builder.georeg` -> :mod:`~uavid3d.builder.sparse` -> :mod:`~uavid3d.builder.publish`.
The runner's view of each stage (parameters, raw inputs): :mod:`~uavid3d.builder.stages`.
Recipes: :mod:`~uavid3d.builder.recipe` (schema, loading), :mod:`~uavid3d.builder.validate`
(rules), :mod:`~uavid3d.builder.inputs` (opening the inputs); executors:
:mod:`~uavid3d.builder.executor`; scene proposals: :mod:`~uavid3d.builder.proposal`. The
commands are in :mod:`uavid3d.cli.build`.
"""

from .inputs import check_inputs
from .pipeline import STAGES, BuildResult, register_stage, run_build
from .recipe import Recipe, RecipeError, load_recipe

__all__ = ["STAGES", "BuildResult", "Recipe", "RecipeError", "check_inputs", "load_recipe",
           "register_stage", "run_build"]  # fmt: skip

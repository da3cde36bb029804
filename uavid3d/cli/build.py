"""Commands ``uavid3d build`` and ``uavid3d recipes propose|check``: parse, call the builder,
print the results."""

from __future__ import annotations

import sys


def _cmd_build(args) -> int:
    from ..builder.common import BuildError
    from ..builder.executor import make_executor
    from ..builder.inputs import check_workdir, require_inputs
    from ..builder.pipeline import QaRefused, run_build
    from ..builder.recipe import RecipeError, load_recipes

    recipes = load_recipes(args.recipe, inputs=args.inputs)
    if args.scene:
        recipes = [r for r in recipes if r.scene in args.scene]
        if not recipes:
            raise RecipeError(f"{args.recipe}: no scene named {', '.join(args.scene)}")
    for r in recipes:  # every scene's inputs before any work
        require_inputs(r)
    check_workdir(args.workdir)
    refused = 0
    with make_executor(args.scheduler, args.workers) as ex:
        for r in recipes:
            try:
                res = run_build(r, args.workdir, until=args.until, rerun_from=args.rerun_from,
                                overwrite=args.overwrite, executor=ex, accept_qa=args.accept_qa)  # fmt: skip
            except QaRefused as e:  # the other scenes still build; the work stays for inspection
                for line in e.lines:
                    print(f"uavid3d build: {r.scene}: QA failed: {line}", file=sys.stderr)
                refused += 1
                continue
            except BuildError as e:
                print(f"uavid3d build: {r.scene}: failed: {e}", file=sys.stderr)
                return 1
            for name, st in res.stages.items():
                print(f"{r.scene:16s} {name:10s} {st['status']:7s} {st['seconds']:8.1f} s")
            if res.manifest.exists():
                print(f"published: {res.manifest.parent}")
    if refused:
        print(f"uavid3d build: {refused} scene(s) not published: geometry outside the bounds of georef.qa "
              "(figures in WORKDIR/build/<scene>/georeg/georeg.json; --accept-qa publishes them marked)",
              file=sys.stderr)  # fmt: skip
    return 1 if refused else 0


def _cmd_check(args) -> int:
    from ..builder.inputs import check_inputs
    from ..builder.recipe import load_recipes

    bad = 0
    for path in args.recipes:
        for recipe in load_recipes(path, inputs=args.inputs):
            problems = check_inputs(recipe)
            for p in problems:
                print(p, file=sys.stderr)
            print(f"{path} [{recipe.scene}]: {'ok' if not problems else f'{len(problems)} problem(s)'}")
            bad += bool(problems)
    return 1 if bad else 0


def _cmd_propose(args) -> int:
    from ..builder.proposal import propose

    res = propose(args.sequences_dir, args.out, template=args.template, keyframes=args.keyframes,
                  min_inliers=args.min_inliers, prefix=args.prefix, overwrite=args.overwrite)  # fmt: skip
    for scene, seqs in res.scenes.items():
        print(f"{scene}: {' '.join(seqs)}")
    for p in res.recipes:
        print(f"wrote {p}")
    return 0


def _register_build(subparsers, stages: list[str]) -> None:
    p = subparsers.add_parser("build", help="build a scene from a recipe (resumable)",
                              description="Build the scene of RECIPE into WORKDIR/dataset/<scene>. "
                              "Stages: " + " -> ".join(stages) + ". Finished stages are skipped while "
                              "their records are valid.")  # fmt: skip
    p.add_argument("recipe", metavar="RECIPE")
    p.add_argument("--inputs", metavar="DIR", help="folder the recipe's paths are relative to (default: its 'inputs:')")
    p.add_argument("--workdir", metavar="DIR", default="work", help="work folder (default: ./work)")
    p.add_argument("--until", metavar="STAGE", choices=stages, help="stop after STAGE")
    p.add_argument("--rerun-from", metavar="STAGE", choices=stages, help="rebuild STAGE and the ones after it")
    p.add_argument("--overwrite", action="store_true", help="rebuild every stage")
    p.add_argument("--accept-qa", action="store_true",
                   help="publish a scene whose geometry fails the georef.qa bounds; scene.json marks it and the "
                        "loader warns")  # fmt: skip
    p.add_argument("--scheduler", default="local", metavar="local|processes|dask://HOST:PORT",
                   help="where per-frame and per-scene tasks run (default: local)")  # fmt: skip
    p.add_argument("--workers", type=int, metavar="N", help="processes for --scheduler processes")
    p.add_argument("--scene", action="append", metavar="ID", help="build only this scene of the recipe (repeatable)")
    p.set_defaults(func=_cmd_build)


def _register_recipes(subparsers) -> None:
    r = subparsers.add_parser("recipes", help="check recipes, or propose them from a folder of sequences")
    sub = r.add_subparsers(dest="recipes_command", metavar="propose|check", required=True)
    c = sub.add_parser("check", help="validate recipes and open their inputs")
    c.add_argument("recipes", nargs="+", metavar="RECIPE")
    c.add_argument("--inputs", metavar="DIR")
    c.set_defaults(func=_cmd_check)
    q = sub.add_parser("propose", help="group sequences into scenes by visual overlap and write recipes")
    q.add_argument("sequences_dir", metavar="SEQUENCES_DIR",
                   help="a folder of sequences (SEQ/Images/*.png, SEQ/*.png or video files), or a UAVid "
                   "root with train/valid/test")  # fmt: skip
    q.add_argument("--out", metavar="DIR", default="recipes/proposed", help="where to write the recipes")
    q.add_argument("--template", metavar="RECIPE", help="recipe whose settings the proposed ones copy")
    q.add_argument("--keyframes", type=int, default=6, help="keyframes per sequence (default 6)")
    q.add_argument("--min-inliers", type=int, default=20,
                   help="verified matches between two keyframes that link their sequences (default 20)")
    q.add_argument("--prefix", default="scene", help="scene id prefix (default 'scene')")
    q.add_argument("--overwrite", action="store_true", help="replace existing recipe files")
    q.set_defaults(func=_cmd_propose)


def register(subparsers) -> None:
    from ..builder.pipeline import stage_names

    _register_build(subparsers, stage_names())
    _register_recipes(subparsers)

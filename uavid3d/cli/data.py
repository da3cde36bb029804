"""Commands: ``pack`` (HDF5 shards, :mod:`uavid3d.data.packed`) and ``splits`` (frame lists,
:mod:`uavid3d.data.splits`)."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def register(sub) -> None:
    _register_pack(sub)
    _register_splits(sub)


# -- pack ------------------------------------------------------------------------------------------
def _register_pack(sub) -> None:
    from ..data.packed import COMPRESSIONS

    p = sub.add_parser(
        "pack",
        help="pack each scene into one HDF5 shard for fast loading",
        description="Pack each scene of a dataset into ROOT/packed/<scene>.h5 (one chunk per "
        "frame). The loader reads shards and files alike; up-to-date shards are kept.",
    )
    p.add_argument("root", help="dataset root (holds dataset.json)")
    p.add_argument("--out", help="shard folder (default ROOT/packed)")
    p.add_argument("--scene", action="append", help="pack only this scene (repeatable)")
    p.add_argument("--compression", choices=COMPRESSIONS, default="none",
                   help="chunk compression (default none: fastest to read)")  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="repack up-to-date shards too")
    p.add_argument("--verify", action="store_true", help="pack nothing: check every frame of the "
                   "shards against its checksums (exit 1 naming each corrupt shard and frame)")  # fmt: skip
    p.set_defaults(func=_main_pack)


def _main_pack(args) -> int:
    from ..data.packed import pack_dataset, verify_shards

    if args.verify:
        n, problems = verify_shards(args.root, args.out)
        for pr in problems:
            print(f"FAIL {pr}")
        print(f"{'FAIL' if problems else 'ok'}: {n} shard(s), {len(problems)} problem(s)")
        return 1 if problems else 0
    paths = pack_dataset(args.root, args.out, scenes=args.scene, compression=args.compression,
                         overwrite=args.overwrite, progress=True)  # fmt: skip
    for p in paths:
        print(p)
    return 0


# -- splits ----------------------------------------------------------------------------------------
def _register_splits(sub) -> None:
    p = sub.add_parser("splits", help="make or check the train/val/test frame lists",
                       description="Split frame lists (<split>_files.txt, '<scene> <frame_id>' "
                       "per line), by scene, never by frame.")  # fmt: skip
    ss = p.add_subparsers(dest="splits_command", metavar="ACTION")
    m = ss.add_parser("make", help="derive the split from your UAVid copy's train/valid/test folders")
    m.add_argument("uavid_root", metavar="UAVID_ROOT", help="UAVid copy (train/, valid/, test/ inside)")
    m.add_argument("--data", required=True, help="the built dataset root (its scenes group the sequences)")
    m.add_argument("--out", default="splits/uavid", help="output folder (default splits/uavid)")
    m.set_defaults(func=_main_make)
    s = ss.add_parser("synthetic", help="frame lists for a dataset of the synthetic presets")
    s.add_argument("data", metavar="DATASET", help="synthetic dataset root")
    s.add_argument("--out", help="output folder (default DATASET/splits, where the loader looks first)")
    s.set_defaults(func=_main_synthetic)
    c = ss.add_parser("check", help="every listed frame exists; no scene spans train and test")
    c.add_argument("dirs", nargs="*", metavar="SPLITS_DIR",
                   help="folders of frame lists (default: each folder of ./splits that has some)")
    c.add_argument("--data", help="dataset root to check the frames against")
    c.set_defaults(func=_main_check)
    p.set_defaults(func=lambda _args: _usage(p))


def _usage(parser) -> int:
    parser.print_help()
    return 2


def _print_counts(out, counts: dict) -> None:
    print(f"{out}: " + ", ".join(f"{k} {v} frames" for k, v in counts.items()))


def _main_make(args) -> int:
    from ..data.splits import make_uavid_splits

    _print_counts(args.out, make_uavid_splits(args.uavid_root, args.data, args.out))
    return 0


def _main_synthetic(args) -> int:
    from ..data.splits import SYNTHETIC_SCENE_SPLITS, make_scene_splits

    out = args.out or str(Path(args.data) / "splits")
    counts = make_scene_splits(
        args.data, SYNTHETIC_SCENE_SPLITS, out, title="Splits of the synthetic presets",
        command=f"uavid3d splits synthetic {args.data} --out {out}",
    )
    _print_counts(out, counts)
    return 0


def _main_check(args) -> int:
    from ..data.splits import check_splits, find_split_dirs

    dirs = [Path(d) for d in args.dirs] or find_split_dirs("splits")
    if not dirs:
        raise InputError("no frame lists under ./splits; name the folders to check")
    failed = False
    for d in dirs:
        problems, notes = check_splits(d, args.data)
        for n in notes:
            print(f"  {n}")
        for pr in problems:
            print(f"FAIL {pr}")
        print(f"{'FAIL' if problems else 'ok'} {d}")
        failed |= bool(problems)
    return 1 if failed else 0

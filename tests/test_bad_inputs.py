"""One error contract everywhere (issue 15): every command, on a table of bad inputs, exits 2 with
one line naming the file and the problem (``uavid3d CMD: error: FILE: ...``), or 1 where the
work failed, and never prints a traceback. The commands run in-process through
``uavid3d.cli.main``, so an exception that escapes fails the test with its own traceback."""

from __future__ import annotations

import errno
import io
import json
import logging
import shutil
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
import yaml
from test_build_support import TINY_RECIPE
from test_dem_inputs import ARC, LAT0, LON0, frame_ell, make_scene, posts, write_point_tif
from test_gdem import write_tif

from uavid3d.cli import main


@pytest.fixture(scope="module")
def bad(tmp_path_factory, tiny_world):
    """Bad files next to a good scene, DEM, recipe and dataset."""
    d = tmp_path_factory.mktemp("bad")
    z, tr = posts(LON0, LAT0 + 60 * ARC, 60, 80)
    good = write_point_tif(d / "good.tif", z, tr)
    (d / "empty.tif").write_bytes(b"")
    (d / "dir.tif").mkdir()
    data = good.read_bytes()
    (d / "trunc.tif").write_bytes(data[: len(data) // 2])  # GDAL wrote the directory last
    _cut_tif(d / "cut.tif", z, tr)
    write_tif(d / "nocrs.tif", z, tr, crs=None, tags={"VERTICAL_DATUM": "ellipsoidal"})
    (d / "tiles.vrt").write_text(_vrt_missing(d))
    (d / "notlas.laz").write_text("x,y,z\n1,2,3\n")
    (d / "afile").write_text("not a folder\n")
    scene = make_scene(d / "ds", frame_ell())
    _truncated_laz(d / "trunc.laz")
    _recipes(d, tiny_world)
    _evaluation(d, tiny_world)
    return {"d": d, "scene": scene, "world": tiny_world}


def _cut_tif(path: Path, z, tr) -> None:
    """A GeoTIFF whose directory is intact but whose last strips are cut off."""
    import rasterio

    with rasterio.open(path, "w", driver="GTiff", height=z.shape[0], width=z.shape[1], count=1, dtype="float32",
                       crs="EPSG:4326", transform=tr, nodata=-32767.0) as ds:  # fmt: skip
        ds.write(z.astype(np.float32), 1)
    data = path.read_bytes()  # no tags added afterwards: the directory is at the start
    path.write_bytes(data[:-2000])


def _vrt_missing(d: Path) -> str:
    return (f'<VRTDataset rasterXSize="10" rasterYSize="10"><SRS>EPSG:4326</SRS>'
            f"<GeoTransform>7.0, 0.0004, 0.0, 52.01, 0.0, -0.0003</GeoTransform>"
            f'<VRTRasterBand dataType="Float32" band="1"><SimpleSource><SourceFilename relativeToVRT="0">'
            f'{d / "gone.tif"}</SourceFilename><SourceBand>1</SourceBand></SimpleSource></VRTRasterBand>'
            "</VRTDataset>")  # fmt: skip


def _truncated_laz(path: Path) -> None:
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.x = np.linspace(0, 100, 60000)
    las.y = las.x
    las.z = las.x
    buf = io.BytesIO()
    las.write(buf, do_compress=True)
    path.write_bytes(buf.getvalue()[:-400])


def _recipes(d: Path, world: Path) -> None:
    base = yaml.safe_load(TINY_RECIPE.read_text())
    base["scenes"] = base["scenes"][:1]

    def write(name, **change):
        r = json.loads(json.dumps(base))
        for dotted, v in change.items():
            node = r
            *head, last = dotted.split(".")
            for k in head:
                node = node[k]
            node[last] = v
        (d / name).write_text(yaml.safe_dump(r))

    write("typo_flightlog.yaml", **{"georef.flightlog.files": "flightlog/{sequnce}.csv"})
    write("typo_masks.yaml", masks="masks/{seqence}")
    inputs = d / "inputs"
    shutil.copytree(world, inputs, ignore=shutil.ignore_patterns("gt", "predictions"))
    shutil.copy(d / "trunc.laz", inputs / "lidar" / "zz_trunc.laz")
    write("trunc_lidar.yaml", **{"georef.lidar.files": ["lidar"]})
    write("ok.yaml")


def _evaluation(d: Path, world: Path) -> None:
    pred = d / "pred"
    pred.mkdir()
    (pred / "model.json").write_text(json.dumps({"kind": "relative-disparity"}))
    real = np.load(world / "predictions" / "da-like" / "seq1_000000.npy")
    with open(pred / "seq1_000000.npy", "wb") as f:  # a header asking for 74.5 GiB, then 1 KiB
        np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (100000, 100000)})
        f.write(b"\0" * 1024)
    cpred = d / "cpred"
    cpred.mkdir()
    (cpred / "model.json").write_text(json.dumps({"kind": "relative-disparity"}))
    np.save(cpred / "seq1_000000.npy", real.astype(np.complex64) * (1 + 1j))
    lst = d / "listdata"
    lst.mkdir()
    (lst / "dataset.json").write_text(json.dumps(["tiny-a", "tiny-b"]))


def cases(b):
    d, sc, w = b["d"], str(b["scene"]), b["world"]

    def prep(dem, *extra):
        return ["gdem", "prepare", str(dem), "--scene", sc, "--out", str(d / "out"), "--density", "0.01", *extra]

    ev = ["--methods", "reference-lsq", "--out", str(d / "ev"), "--quiet"]
    return [
        # (argv, exit code, text the error line holds)
        (["gdem", "info", str(d / "empty.tif")], 2, "empty.tif: not a readable raster"),
        (["gdem", "info", str(d / "trunc.tif")], 2, "trunc.tif: not a readable raster"),
        (["gdem", "info", str(d / "cut.tif")], 2, "cut.tif: cannot read the DEM's heights"),
        (["gdem", "info", str(d / "dir.tif")], 2, "dir.tif: is a folder"),
        (["gdem", "info", str(d / "nocrs.tif")], 2, "nocrs.tif: the DEM has no CRS"),
        (["gdem", "info", str(d / "missing.tif")], 2, "missing.tif: DEM not found"),
        (["gdem", "info", str(d / "tiles.vrt")], 2, "gone.tif: No such file or directory"),
        (prep(d / "empty.tif"), 2, "empty.tif: not a readable raster"),
        (prep(d / "trunc.tif"), 2, "trunc.tif: not a readable raster"),
        (prep(d / "cut.tif"), 2, "cut.tif: cannot read the DEM's heights"),
        (prep(d / "dir.tif"), 2, "dir.tif: is a folder"),
        (prep(d / "nocrs.tif"), 2, "nocrs.tif: the DEM has no CRS"),
        (prep(d / "good.tif", "--dem-datum", "EPSG:abc"), 2, "vertical datum 'EPSG:abc'"),
        (prep(d / "good.tif", "--lidar", str(d / "notlas.laz")), 2, "notlas.laz: not a readable LAS/LAZ"),
        (prep(d / "good.tif", "--lidar", str(d / "trunc.laz")), 2, "trunc.laz: not a readable LAS/LAZ"),
        (["gdem", "prepare", str(d / "good.tif"), "--scene", sc, "--out", str(d / "afile")], 2,
         "afile: --out names an existing file"),
        (["gdem", "prepare", str(d / "good.tif"), "--scene", str(d / "noscene")], 2, "noscene/MANIFEST.json: missing"),
        (["recipes", "check", str(d / "typo_flightlog.yaml"), "--inputs", str(w)], 2,
         "'georef.flightlog.files' may hold only '{sequence}' in braces"),
        (["build", str(d / "typo_masks.yaml"), "--inputs", str(w), "--workdir", str(d / "wd")], 2,
         "'masks' may hold only '{sequence}'"),
        (["build", str(d / "trunc_lidar.yaml"), "--inputs", str(d / "inputs"), "--workdir", str(d / "wd")], 2,
         "zz_trunc.laz: not a readable LAS/LAZ file, or truncated"),
        (["build", str(d / "ok.yaml"), "--inputs", str(w), "--workdir", str(d / "afile")], 2,
         "afile: --workdir names an existing file"),
        (["build", str(d / "ok.yaml"), "--inputs", str(w), "--workdir", str(d / "afile" / "wd")], 2,
         "afile/wd: cannot write the work folder"),
        (["evaluate", "--data", str(w / "gt"), "--pred", str(d / "pred"), *ev], 2,
         "seq1_000000.npy: the .npy header claims shape"),
        (["evaluate", "--data", str(w / "gt"), "--pred", str(d / "cpred"), *ev], 2,
         "seq1_000000.npy: prediction dtype is complex64; must be real numbers (float32), not complex"),
        (["evaluate", "--data", str(d / "listdata"), "--pred", str(d / "pred"), *ev], 2,
         "listdata/dataset.json: must be a JSON object"),
    ]


class _RootToStderr(logging.StreamHandler):
    """The root logger on the current ``sys.stderr``, as a host program's ``basicConfig`` puts
    it: a library's own log line (laspy logs ``IoError: failed to fill whole buffer`` on a
    truncated LAZ) then shows beside ours. The CLI shows its own ``uavid3d`` records itself."""

    stream = property(lambda self: sys.stderr, lambda self, value: None)

    def filter(self, record) -> bool:
        return record.levelno >= logging.WARNING and not record.name.startswith("uavid3d")


def test_every_command_on_bad_inputs_one_line_no_traceback(bad, capsys):
    failures = []
    root, handler = logging.getLogger(), _RootToStderr()
    root.addHandler(handler)
    try:
        for argv, code, text in cases(bad):
            _one_case(argv, code, text, capsys, failures)
    finally:
        root.removeHandler(handler)
    assert not failures, "\n".join(failures)
    # The truncated LAZ was found before any stage ran.
    assert not (bad["d"] / "wd" / "build").exists()


def _one_case(argv, code, text, capsys, failures) -> None:
    rc = main(argv)
    out = capsys.readouterr()
    lines = out.err.splitlines()  # stderr is our one line: no library's own message beside it
    ok = rc == code and len(lines) == 1 and text in lines[0] and "Traceback" not in out.err
    ok = ok and lines[0].startswith(f"uavid3d {argv[0]}: {'error' if code == 2 else 'failed'}: ")
    if not ok:
        failures.append(f"{' '.join(argv[:2])} ... -> rc {rc}, stderr {out.err.strip()[-400:]!r}, wanted {text!r}")


def test_recipes_check_lists_the_truncated_tile(bad, capsys):
    d = bad["d"]
    rc = main(["recipes", "check", str(d / "trunc_lidar.yaml"), "--inputs", str(d / "inputs")])
    out = capsys.readouterr()
    assert rc == 1 and "zz_trunc.laz: not a readable LAS/LAZ file, or truncated" in out.err
    assert "1 problem(s)" in out.out and "Traceback" not in out.err


@pytest.mark.parametrize("exc", [
    PermissionError(errno.EACCES, "Permission denied", "/data/scene/MANIFEST.json"),
    OSError(errno.EROFS, "Read-only file system", "/mnt/ro/work/.lock"),
    IsADirectoryError(errno.EISDIR, "Is a directory", "/data/dem.tif"),
    FileNotFoundError(errno.ENOENT, "No such file or directory", "/data/gone.laz"),
])  # fmt: skip
def test_os_errors_on_user_paths_are_one_line(exc, monkeypatch, capsys):
    """At the command boundary an OSError naming a file is bad input: exit 2, one line naming
    the file (root ignores file modes, so the errors are raised by the command itself)."""
    _command_raising(monkeypatch, exc)
    assert main(["gdem", "info", "x.tif"]) == 2
    err = capsys.readouterr().err
    assert err == f"uavid3d gdem: error: {exc.filename}: {exc.strerror}\n"


@pytest.mark.parametrize("exc", [OSError(errno.ENOMEM, "Cannot allocate memory"), RuntimeError("a bug")])
def test_other_failures_keep_their_traceback(exc, monkeypatch):
    """An unexpected exception is a bug: it is not turned into one line."""
    _command_raising(monkeypatch, exc)
    with pytest.raises(type(exc)):
        main(["gdem", "info", "x.tif"])


def _command_raising(monkeypatch, exc) -> None:
    import uavid3d.cli as cli

    build = cli.build_parser

    def parser():
        p = build()
        real = p.parse_args

        def parse(argv=None):
            args = real(argv)

            def fail(_args):
                raise exc

            args.func = fail
            return args

        p.parse_args = parse
        return p

    monkeypatch.setattr(cli, "build_parser", parser)


def _read_only_run(ro: Path, argv: list[str]):
    """``python -m uavid3d.cli ARGV`` in a private mount namespace where ``ro`` is a read-only
    bind mount of itself (a real EROFS even for root, which file modes do not stop; the mount
    is gone with the process). None when this machine does not allow it."""
    import shutil as sh
    import subprocess

    if sh.which("unshare") is None or sh.which("mount") is None:
        return None
    script = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" || exit 97; shift; exec "$@"'
    p = subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", script, str(ro),
                        "ignored", sys.executable, "-m", "uavid3d.cli", *argv],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    return None if p.returncode == 97 or "unshare:" in p.stderr else p


def test_read_only_filesystem_is_one_line(bad, tmp_path):
    """A work or output folder on a read-only file system, for real: exit 2, one line naming it."""
    d, w = bad["d"], bad["world"]
    ro = tmp_path / "ro"
    (ro / "wd").mkdir(parents=True)
    runs = [
        (["build", str(d / "ok.yaml"), "--inputs", str(w), "--workdir", str(ro / "wd")], "wd: cannot write the work folder"),
        (["synth", "tiny", "--out", str(ro / "world"), "--no-progress"], "world: Read-only file system"),
        (["evaluate", "--data", str(w / "gt"), "--pred", str(w / "predictions" / "da-like"), "--methods",
          "reference-lsq", "--out", str(ro / "ev"), "--quiet"], "ev: Read-only file system"),
    ]  # fmt: skip
    for argv, text in runs:
        p = _read_only_run(ro, argv)
        if p is None:
            pytest.skip("no private read-only mount here (needs unshare and mount with CAP_SYS_ADMIN)")
        lines = p.stderr.splitlines()
        assert p.returncode == 2 and len(lines) == 1, (argv[0], p.returncode, p.stderr[-600:])
        assert lines[0].startswith(f"uavid3d {argv[0]}: error: ") and text in lines[0] and "Read-only" in lines[0]
    assert not any(ro.rglob("*.*"))  # nothing was written under it

"""Recipes: validation messages name the file and the key; inputs are checked cheaply and every
bad input gives one clear error naming the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from test_build_support import REPO, TINY_RECIPE

from uavid3d.builder.inputs import check_inputs, require_inputs
from uavid3d.builder.pipeline import run_build
from uavid3d.builder.recipe import RecipeError, load_recipe, load_recipes, parse_recipe
from uavid3d.errors import InputError

MINIMAL = {
    "scene": "s1",
    "location": {"crs": "EPSG:25832", "vertical_datum": "DHHN2016", "global_shift": [0, 0, 0]},
    "sequences": [{"name": "seq1", "images": "sequences/seq1/Images"}],
    "georef": {"preset": "none"},
}


def write(tmp_path, data, name="recipe.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def test_every_shipped_recipe_parses():
    for p in sorted((REPO / "recipes").rglob("*.yaml")):
        recipes = load_recipes(p)
        assert recipes, p
        for r in recipes:
            assert r.sequences or p.name == "template.yaml"
    names = {p.stem for p in (REPO / "recipes" / "synthetic").glob("*.yaml")}
    assert names >= {"flat-urban", "hilly-mixed", "flat-shallow", "hilly-lake", "tiny"}


def test_typo_key_names_file_and_suggests(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = dict(MINIMAL)
    d["sequnces"] = d.pop("sequences")
    write(tmp_path, d)
    with pytest.raises(RecipeError) as e:
        load_recipe("recipe.yaml")
    assert str(e.value) == "recipe.yaml: unknown key 'sequnces' (did you mean 'sequences'?)"


def test_nested_typo_and_types(tmp_path):
    d = {**MINIMAL, "sfm": {"overlapp": 5}}
    with pytest.raises(RecipeError, match=r"unknown key 'sfm.overlapp' \(did you mean 'sfm.overlap'\?\)"):
        load_recipe(write(tmp_path, d))
    d = {**MINIMAL, "frames": {"size": "big"}}
    with pytest.raises(RecipeError, match=r"recipe.yaml: 'frames.size' must be a list of an integer"):
        load_recipe(write(tmp_path, d))
    d = {k: v for k, v in MINIMAL.items() if k != "location"}
    with pytest.raises(RecipeError, match="missing required key 'location'"):
        load_recipe(write(tmp_path, d))
    d = {**MINIMAL, "sfm": {"preset": "sequentail-incremental"}}
    with pytest.raises(RecipeError, match="did you mean 'sequential-incremental'"):
        load_recipe(write(tmp_path, d))
    d = {**MINIMAL, "location": {"crs": "EPSG:4326", "vertical_datum": "x"}}
    with pytest.raises(RecipeError, match="projected metric CRS"):
        load_recipe(write(tmp_path, d))
    bad = tmp_path / "bad.yaml"
    bad.write_text("scene: [unclosed\n")
    with pytest.raises(RecipeError, match=r"bad.yaml:\d+: not valid YAML"):
        load_recipe(bad)


def test_datum_mismatch_needs_explicit_offset(tmp_path):
    d = {**MINIMAL, "georef": {"flightlog": {"files": "fl/{sequence}.csv", "vertical_datum": "ellipsoidal"},
                               "lidar": {"files": ["l.las"]}}}  # fmt: skip
    with pytest.raises(RecipeError, match="height_offset_m' is required.*ellipsoidal.*DHHN2016"):
        load_recipe(write(tmp_path, d))


def test_multi_scene_recipe(tmp_path):
    d = {k: v for k, v in MINIMAL.items() if k not in ("scene", "sequences")}
    d["scenes"] = [{"scene": "a", "sequences": [{"name": "s1", "images": "x"}]},
                   {"scene": "b", "sequences": [{"name": "s2", "video": "v.mp4"}], "depth_range": [50, 250]}]  # fmt: skip
    ra, rb = load_recipes(write(tmp_path, d))
    assert (ra.scene, rb.scene) == ("a", "b")
    assert rb.depth_range == [50.0, 250.0] and ra.depth_range == [30.0, 150.0]
    assert ra.location.crs == rb.location.crs == "EPSG:25832"
    d["scenes"][1]["sequnces"] = []
    with pytest.raises(RecipeError, match=r"unknown key 'scenes\[1\].sequnces' \(did you mean 'scenes\[1\].sequences'\?\)"):
        load_recipes(write(tmp_path, d))
    with pytest.raises(RecipeError, match="holds 2 scenes"):
        d["scenes"][1].pop("sequnces")
        load_recipe(write(tmp_path, d))


def test_inputs_resolve_against_recipe_and_override(tmp_path):
    (tmp_path / "data").mkdir()
    r = parse_recipe({**MINIMAL, "inputs": "data"}, path=tmp_path / "r.yaml")
    assert r.inputs_dir == (tmp_path / "data").resolve()
    r = parse_recipe({**MINIMAL, "inputs": "data"}, path=tmp_path / "r.yaml", inputs=tmp_path)
    assert r.inputs_dir == tmp_path.resolve()


def test_tiny_recipe_inputs_ok(tiny_world):
    for r in load_recipes(TINY_RECIPE, inputs=tiny_world):
        assert check_inputs(r) == []


def _copy_world(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("gt", "predictions"))
    return dst


def _build_error(recipe) -> str:
    with pytest.raises(InputError) as e:
        run_build(recipe, recipe.inputs_dir.parent / "work")
    return str(e.value)


def test_bad_inputs_each_name_the_file(tiny_world, tmp_path):
    w = _copy_world(tiny_world, tmp_path / "w")
    rec = lambda: load_recipe(TINY_RECIPE, inputs=w, scene="tiny-a")  # noqa: E731

    # missing sequence folder
    shutil.move(w / "sequences" / "seq2", tmp_path / "seq2")
    msg = _build_error(rec())
    assert msg.startswith(f"{w / 'sequences' / 'seq2' / 'Images'}: sequence folder not found"), msg
    shutil.move(tmp_path / "seq2", w / "sequences" / "seq2")

    # images of mixed sizes
    odd = w / "sequences" / "seq2" / "Images" / "000002.png"
    img = cv2.imread(str(odd))
    cv2.imwrite(str(odd), cv2.resize(img, (100, 50)))
    msg = _build_error(rec())
    assert msg.startswith(f"{odd}: image is 100x50"), msg
    assert "one image size" in msg
    cv2.imwrite(str(odd), img)

    # unreadable LAS
    las = sorted((w / "lidar").glob("*.las"))[0]
    good = las.read_bytes()
    las.write_bytes(b"not a las file at all" * 10)
    msg = _build_error(rec())
    assert msg.startswith(f"{las}: not a readable LAS/LAZ file"), msg
    las.write_bytes(good)

    # GCP file with a wrong CRS line: a CRS pyproj does not know, then another valid CRS
    gcp = w / "gcp_list.txt"
    lines = gcp.read_text().splitlines()
    gcp.write_text("\n".join(["EPSG:999999"] + lines[1:]) + "\n")
    msg = _build_error(rec())
    assert msg.startswith(f"{gcp}: line 1 (the CRS line): not a coordinate reference system"), msg
    gcp.write_text("\n".join(["EPSG:32633"] + lines[1:]) + "\n")
    msg = _build_error(rec())
    assert msg.startswith(f"{gcp}: line 1: GCP CRS is WGS 84 / UTM zone 33N"), msg
    gcp.write_text("\n".join(lines) + "\n")

    require_inputs(rec())  # all restored


def test_require_inputs_counts_further_problems(tiny_world, tmp_path):
    w = _copy_world(tiny_world, tmp_path / "w")
    shutil.rmtree(w / "sequences")
    with pytest.raises(RecipeError, match=r"sequence folder not found .*\(and 1 more problems"):
        require_inputs(load_recipe(TINY_RECIPE, inputs=w, scene="tiny-a"))


def test_image_sampling_fields(tmp_path):
    d = {**MINIMAL, "sequences": [{"name": "s", "images": "x", "step": 0}]}
    with pytest.raises(RecipeError, match=r"'sequences\[0\].step' must be >= 1"):
        load_recipe(write(tmp_path, d))
    d = {**MINIMAL, "sequences": [{"name": "s", "images": "x", "video": "y.mp4"}]}
    with pytest.raises(RecipeError, match="exactly one of 'images'"):
        load_recipe(write(tmp_path, d))
    assert np.isclose(load_recipe(write(tmp_path, MINIMAL)).frames.size[1], 1024)

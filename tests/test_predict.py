"""``uavid3d predict`` through the real ``transformers`` code path, offline: tiny randomly
initialised models built from configs (Depth Anything with a tiny Dinov2 backbone and Depth
Anything V2's own processor settings; ZoeDepth with its default processor) saved with
``save_pretrained``, run on a tiny fake dataset with val / test / train scenes. The output must
validate and score, carry the right kind, equal the model + processor + protocol resize
computed directly, and resume without redoing frames."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest
import yaml

pytest.importorskip("transformers")
pytest.importorskip("torch")

from uavid3d import PROTOCOL_VERSION  # noqa: E402
from uavid3d.cli import main  # noqa: E402
from uavid3d.store import read_scene  # noqa: E402

H, W = 48, 96
SPLIT = {"alpha": "val", "beta": "test", "gamma": "train"}


@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    from uavid3d.data.fake import make_fake_dataset
    from uavid3d.data.splits import make_scene_splits

    root = tmp_path_factory.mktemp("gt")
    make_fake_dataset(root, scenes=tuple(SPLIT), frames_per_sequence=2, size=(H, W),
                      sparse_every=0, seed=1)  # fmt: skip
    make_scene_splits(root, SPLIT, root / "splits", title="test", command="test")
    return root


@pytest.fixture(scope="module")
def da_model(tmp_path_factory):
    from uavid3d.perf.models import tiny_depth_anything

    return tiny_depth_anything(tmp_path_factory.mktemp("da"))


@pytest.fixture(scope="module")
def zoe_model(tmp_path_factory):
    import torch
    from transformers import (
        Dinov2Config,
        ZoeDepthConfig,
        ZoeDepthForDepthEstimation,
        ZoeDepthImageProcessor,
    )

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("zoe")
    bb = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
                      intermediate_size=64, patch_size=16, image_size=384, initializer_range=0.2,
                      out_features=["stage1", "stage2", "stage3", "stage4"],
                      reshape_hidden_states=False)  # fmt: skip
    cfg = ZoeDepthConfig(backbone_config=bb, backbone_hidden_size=32, patch_size=16,
                         neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16,
                         bottleneck_features=16, num_relative_features=8, bin_embedding_dim=16,
                         num_attractors=[4, 4, 2, 1], initializer_range=0.2,
                         bin_configurations=[{"n_bins": 16, "min_depth": 1.0,
                                              "max_depth": 300.0, "name": "uav"}])  # fmt: skip
    ZoeDepthForDepthEstimation(cfg).eval().save_pretrained(folder)
    ZoeDepthImageProcessor().save_pretrained(folder)  # Intel/zoedepth-* settings (pads)
    return folder


def _predict(capsys, gt, model, out, *extra) -> dict:
    capsys.readouterr()
    rc = main(["predict", "--data", str(gt), "--split", "all", "--model", str(model),
               "--out", str(out), "--no-progress", "--json", *extra])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def _direct(model_dir, rgb: np.ndarray) -> np.ndarray:
    """The raw output of the model for one frame, computed with transformers alone."""
    import torch
    from transformers import AutoImageProcessor, AutoModelForDepthEstimation

    proc = AutoImageProcessor.from_pretrained(model_dir, local_files_only=True)
    net = AutoModelForDepthEstimation.from_pretrained(model_dir, local_files_only=True).eval()
    with torch.no_grad():
        return net(**proc(images=[rgb], return_tensors="pt")).predicted_depth[0].numpy()


def _frames(gt, scene):
    sc = read_scene(gt / scene)
    return sc, [r.frame_id for r in sc.frames]


def test_depth_anything_submission_validates_scores_and_matches(gt, da_model, tmp_path, capsys):
    from uavid3d.bench import evaluate
    from uavid3d.metrics import resize_prediction

    sub = tmp_path / "sub"
    s = _predict(capsys, gt, da_model, sub, "--scaling", "reference-lsq")
    assert (s["frames"], s["predicted"], s["skipped"]) == (4, 4, 0)  # val + test, not train
    assert s["kind"] == "relative-disparity" and (s["device"], s["precision"]) == ("cpu", "fp32")
    assert sorted(p.parent.name for p in sub.glob("*/*.npy")) == ["alpha"] * 2 + ["beta"] * 2
    meta = yaml.safe_load((sub / "submission.yaml").read_text())
    assert meta["prediction_kind"] == "relative-disparity" and meta["protocol_version"] == PROTOCOL_VERSION
    assert meta["model_revision"].startswith("sha256:")
    assert (meta["device"], meta["precision"]) == ("cpu", "fp32")
    assert main(["submit", "validate", str(sub), "--data", str(gt)]) == 0
    assert main(["submit", "evaluate", str(sub), "--data", str(gt), "--out", str(tmp_path / "ev")]) == 0
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert np.isfinite(summary["beta"]["reference-lsq"]["abs_rel"])

    sc, fids = _frames(gt, "beta")
    raw = _direct(da_model, sc.load_rgb(fids[0]))
    assert raw.shape[0] % 14 == 0 and raw.shape != (H, W)  # the 518-multiple resize happened
    want = resize_prediction(raw, (H, W))
    assert evaluate.resize_prediction is resize_prediction  # the protocol's one resize
    got = np.load(sub / "beta" / f"{fids[0]}.npy")
    assert got.dtype == np.float32 and got.shape == (H, W)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * float(np.abs(want).max()))

    # Resume: nothing is redone; a removed frame is the only one predicted again.
    mtimes = {p: p.stat().st_mtime_ns for p in sub.glob("*/*.npy")}
    assert _predict(capsys, gt, da_model, sub)["predicted"] == 0
    assert {p: p.stat().st_mtime_ns for p in sub.glob("*/*.npy")} == mtimes
    (sub / "alpha" / f"{_frames(gt, 'alpha')[1][1]}.npy").unlink()
    again = _predict(capsys, gt, da_model, sub)
    assert (again["predicted"], again["skipped"]) == (1, 3)


def test_zoedepth_is_metric_and_padding_is_undone(gt, zoe_model, tmp_path, capsys):
    from uavid3d.metrics import resize_prediction

    sub = tmp_path / "zoe"
    s = _predict(capsys, gt, zoe_model, sub, "--split", "test", "--scaling", "none",
                 "--batch-size", "1")  # fmt: skip
    assert (s["frames"], s["kind"]) == (2, "metric-depth")
    assert yaml.safe_load((sub / "submission.yaml").read_text())["prediction_kind"] == "metric-depth"
    assert main(["submit", "validate", str(sub), "--data", str(gt), "--split", "test"]) == 0
    sc, fids = _frames(gt, "beta")
    raw = _direct(zoe_model, sc.load_rgb(fids[1]))
    ph, pw = int(np.sqrt(H / 2) * 3), int(np.sqrt(W / 2) * 3)  # ZoeDepth's reflect padding
    want = resize_prediction(raw, (H + 2 * ph, W + 2 * pw))[ph : ph + H, pw : pw + W]
    got = np.load(sub / "beta" / f"{fids[1]}.npy")
    assert float(want.std()) > 0  # a varying output, so the crop is really checked
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5 * float(np.abs(want).max()))


def test_a_custom_predictor_plugs_in(gt, tmp_path):
    """The Predictor protocol: any object with these attributes and ``predict``."""
    from uavid3d.bench.predict import predict
    from uavid3d.models import Predictor

    class Inverse:
        kind, model_id, revision, device, precision = "relative-disparity", "grey", "1", "cpu", "fp32"

        def predict(self, images, focal_px=None):
            return [1.0 + im.mean(axis=2, dtype=np.float32) / 255 for im in images]

    assert isinstance(Inverse(), Predictor)
    s = predict(gt, "val", Inverse(), tmp_path / "sub", progress=False, scaling=["reference-lsq"])
    assert (s.frames, s.predicted, s.model) == (2, 2, "grey")
    assert main(["submit", "validate", str(tmp_path / "sub"), "--data", str(gt), "--split", "val"]) == 0


def _one_line_error(capsys, argv, *needles):
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for n in needles:
        assert n in err, err


def test_errors_are_one_line(gt, da_model, tmp_path, capsys, monkeypatch):
    args = ["predict", "--data", str(gt), "--split", "val", "--out", str(tmp_path / "o"),
            "--no-progress", "--model"]  # fmt: skip
    no_weights = tmp_path / "no-weights"
    no_weights.mkdir()
    for name in ("config.json", "preprocessor_config.json"):
        shutil.copy(f"{da_model}/{name}", no_weights / name)
    _one_line_error(capsys, args + [str(no_weights)], "no weights", "hf download")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    _one_line_error(capsys, args + ["depth-anything/Depth-Anything-V2-Small-hf"],
                    "not in the local Hugging Face cache", "hf download")  # fmt: skip
    monkeypatch.setitem(sys.modules, "transformers", None)  # as if it were not installed
    _one_line_error(capsys, args + [str(da_model)], "pip install 'uavid3d[models]'")

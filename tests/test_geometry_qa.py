"""The geometry gate of the georeg stage (issue: every published camera right or the scene
refused): a deliberately broken merge, the gate's refusal and --accept-qa, and the per-frame
quality columns of frames.csv. Truth: the synthetic world's gt/."""

from __future__ import annotations

import dataclasses
import json
import shutil
import warnings

import numpy as np
import pytest
from test_build_support import TINY_RECIPE, run_cli, synthetic_reconstruction


def _break_merge(sfm_src, sfm_dst, sequence: str, frames_info) -> None:
    """Copy the sfm stage output and move one sequence of its model by a wrong similarity (4
    deg, scale x1.08, a quarter of the model's extent): what a merge on wrong ties gives."""
    import pycolmap

    from uavid3d.builder.georeg_qa import apply_to_images
    from uavid3d.builder.icp import sim3_matrix

    shutil.copytree(sfm_src, sfm_dst)
    rec = pycolmap.Reconstruction(str(sfm_dst / "model"))
    seq_of = {f["image"].split("/", 1)[1]: f["sequence"] for f in frames_info["frames"]}
    mine = {i for i in rec.reg_image_ids() if seq_of[rec.images[i].name] == sequence}
    own = [p for p in rec.point3D_ids() if all(int(e.image_id) in mine for e in rec.points3D[p].track.elements)]
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    c = np.array([rec.images[i].projection_center() for i in mine]).mean(0)
    a = np.radians(4.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    s = 1.08
    t = c - s * R @ c + 0.25 * (xyz.max(0) - xyz.min(0)) * np.array([1.0, 0.5, 0.0])
    apply_to_images(rec, mine, own, sim3_matrix(s, R, t))
    rec.write_binary(str(sfm_dst / "model"))


def _georeg(recipe, root, sfm_dir):
    from uavid3d.builder.georeg import main
    from uavid3d.builder.stages import _georeg_conf

    main(_georeg_conf(recipe), recipe, root / "frames", sfm_dir, root / "georeg")
    return json.loads((root / "georeg" / "georeg.json").read_text())


def _two_halves(world, out):
    """tiny's seq3 (one forward pass) delivered as two sequences, seq3a (frames 0-5) and seq3b
    (6-11): raw inputs as a user would have them (images, flight logs, GCP rows per sequence)."""
    out.mkdir()
    for name in ("lidar", "gdem", "gt"):
        (out / name).symlink_to(world / name)
    imgs = sorted((world / "sequences" / "seq3" / "Images").glob("*.png"))
    for seq, part in (("seq3a", imgs[:6]), ("seq3b", imgs[6:])):
        d = out / "sequences" / seq / "Images"
        d.mkdir(parents=True)
        for p in part:
            (d / p.name).symlink_to(p)
        (out / "flightlog").mkdir(exist_ok=True)
        shutil.copy(world / "flightlog" / "seq3.csv", out / "flightlog" / f"{seq}.csv")  # rows name their image
    rows = (world / "gcp_list.txt").read_text().splitlines()
    fix = [r.replace("seq3/", "seq3a/" if int(r.split()[5].split("/")[-1][:6]) < 6 else "seq3b/")
           if " seq3/" in r else r for r in rows[1:]]  # fmt: skip
    (out / "gcp_list.txt").write_text("\n".join([rows[0], *fix]) + "\n")
    return out


def _errors_vs_truth(root, gt_scene) -> dict[str, float]:
    """Camera-centre error (m) of each registered frame of a georeg output, by sequence (max)."""
    import pycolmap

    from uavid3d.builder.frames import read_frames_json
    from uavid3d.camera import camera_center
    from uavid3d.store import read_scene

    rec = pycolmap.Reconstruction(str(root / "georeg" / "model"))
    shift = np.array(json.loads((root / "georeg" / "georeg.json").read_text())["global_shift"])
    gt = read_scene(gt_scene)
    by = {f.frame_id: f for f in gt.frames}
    src = {f["image"].split("/", 1)[1]: f for f in read_frames_json(root / "frames")["frames"]}
    out: dict[str, float] = {}
    for i in rec.reg_image_ids():
        f = src[rec.images[i].name]
        gid = "seq3_" + f["source"].rsplit("/", 1)[-1][:6]
        e = np.linalg.norm(rec.images[i].projection_center() + shift - gt.meta.global_shift
                           - camera_center(by[gid].cam_from_world))  # fmt: skip
        out[f["sequence"]] = max(out.get(f["sequence"], 0.0), float(e))
    return out


def test_broken_merge_is_repaired_or_refused(small_world, tmp_path):
    """A forward pass delivered as two sequences, merged by SfM, then the second one moved by a
    wrong similarity inside the SfM model (4 deg, x1.08, metres aside): the per-sequence check
    finds it by its GCP residuals, splits it off and re-aligns it on its own GCPs, and the
    repaired cameras are back near the truth; or else the gate refuses the scene."""
    import yaml

    from uavid3d.builder.frames import read_frames_json
    from uavid3d.builder.pipeline import run_build
    from uavid3d.builder.recipe import parse_recipe

    raw = _two_halves(small_world, tmp_path / "raw")
    data = yaml.safe_load(TINY_RECIPE.read_text())
    b = next(s for s in data.pop("scenes") if s["scene"] == "tiny-b")
    data.update(scene="tiny-b", frames={**data["frames"], "size": [192, 384]},
                sequences=[{"name": s, "images": f"sequences/{s}/Images"} for s in ("seq3a", "seq3b")])  # fmt: skip
    assert b["sequences"][0]["name"] == "seq3"
    recipe = parse_recipe(data, path=tmp_path / "r.yaml", inputs=raw)
    run_build(recipe, tmp_path / "w", until="georeg")
    ref = tmp_path / "w" / "build" / "tiny-b"
    good = _errors_vs_truth(ref, small_world / "gt" / "tiny-b")
    assert sorted(good) == ["seq3a", "seq3b"] and max(good.values()) < 1.0, good
    root = tmp_path / "b"
    root.mkdir()
    (root / "frames").symlink_to(ref / "frames")
    _break_merge(ref / "sfm", tmp_path / "sfm", "seq3b", read_frames_json(ref / "frames"))
    qa = _georeg(recipe, root, tmp_path / "sfm")["qa"]
    assert "seq3b" in qa["repairs"], qa["repairs"]
    rep = qa["repairs"]["seq3b"]
    assert rep["before"]["gcp_rmse_m"] > 3 * qa["thresholds"]["gcp_rmse_m"], rep["before"]
    errs = _errors_vs_truth(root, small_world / "gt" / "tiny-b")
    if qa["passed"]:
        assert rep["action"] == "split and re-aligned" and rep["anchors"] == "GCPs", rep
        assert max(errs.values()) < 1.0, errs
    else:
        assert "seq3b" in qa["failures"], qa


def _strict(recipe):
    r = dataclasses.replace(recipe, georef=dataclasses.replace(recipe.georef))
    r.georef.qa = dataclasses.replace(r.georef.qa, lidar_offset_m=1e-4)
    return r


def test_gate_refuses_a_sequence_sfm_lost(tiny_reference, tiny_recipe, tmp_path):
    """Frames SfM did not register are not published. tiny-a's SfM loses its orbit seq1
    entirely (the residuals do not even see it): with the default bound the gate names it with
    its counts and nothing else; seq2 with one frame of four taken out of the model passes."""
    import pycolmap

    from uavid3d.builder.frames import read_frames_json
    from uavid3d.builder.georeg_qa import gate

    ref = tiny_reference[0] / "build" / "tiny-a"
    seq_of = {f["image"].split("/", 1)[1]: f["sequence"] for f in read_frames_json(ref / "frames")["frames"]}
    assert sorted(seq_of.values()).count("seq2") == 4
    # The tiny recipe turns the bound off (its seq1 never registers); here it is the default's.
    recipe = dataclasses.replace(tiny_recipe, georef=dataclasses.replace(
        tiny_recipe.georef, qa=dataclasses.replace(tiny_recipe.georef.qa, min_registered_fraction=None)))
    for drop in (0, 1):
        root, sfm = tmp_path / f"r{drop}", tmp_path / f"sfm{drop}"
        root.mkdir()
        (root / "frames").symlink_to(ref / "frames")
        shutil.copytree(ref / "sfm", sfm)
        rec = pycolmap.Reconstruction(str(sfm / "model"))
        for i in sorted(i for i in rec.reg_image_ids() if seq_of[rec.images[i].name] == "seq2")[:drop]:
            rec.deregister_frame(rec.images[i].frame_id)
        rec.write_binary(str(sfm / "model"))
        qa = _georeg(recipe, root, sfm)["qa"]
        assert qa["thresholds"]["min_registered_fraction"] == 0.5
        assert qa["failures"]["seq1"] == ["0 of 4 frames registered (< 50 %)"] and not qa["passed"]
        s = qa["sequences"]["seq2"]
        assert (s["frames_registered"], s["frames_total"]) == (4 - drop, 4)
        assert not any("registered" in ln for ln in qa["failures"].get("seq2", [])), qa["failures"]
    # Under half but not none: the line, and the residual checks still run.
    fig = {"frames": 1, "frames_registered": 1, "frames_total": 4, "lidar_offset_max_m": 0.9, "gcps": 0}
    assert gate({"s": fig}, {}) == {"s": ["1 of 4 frames registered (< 50 %)",
                                          "SfM->LiDAR offset up to 0.900 m > 0.3 m"]}  # fmt: skip
    assert gate({"s": {**fig, "frames_registered": 2}}, {})["s"] == ["SfM->LiDAR offset up to 0.900 m > 0.3 m"]


def test_gate_refuses_keeps_the_work_and_accept_qa_publishes_marked(tiny_reference, tiny_recipe, tmp_path):
    """Bounds no geometry meets: the build stops after georeg (nothing published, the georeg
    output kept); --accept-qa publishes with scene.json saying so, and the loader warns."""
    from uavid3d.builder.pipeline import QaRefused, run_build
    from uavid3d.data import UAVid3D
    from uavid3d.data.dataset import GeometryQaWarning
    from uavid3d.store import read_scene

    wd, _ = tiny_reference
    work = tmp_path / "w"
    shutil.copytree(wd, work)
    shutil.rmtree(work / "dataset")
    recipe = _strict(tiny_recipe)
    with pytest.raises(QaRefused) as e:
        run_build(recipe, work)
    geo = json.loads((work / "build" / "tiny-a" / "georeg" / "georeg.json").read_text())  # kept
    seqs = sorted(k for k, v in geo["qa"]["sequences"].items() if v["frames"])  # every registered one fails
    assert seqs and [ln.split(":")[0] for ln in e.value.lines] == seqs
    assert all("SfM->LiDAR offset" in ln for ln in e.value.lines)
    assert not (work / "dataset" / "tiny-a").exists()
    res = run_build(recipe, work, accept_qa=True)
    assert res.stages["georeg"]["status"] == "cached"  # the kept work, not redone
    meta = read_scene(res.manifest.parent).meta
    qa = meta.extra["geometry_qa"]
    assert qa["passed"] is False and qa["accepted_despite_failure"] is True
    assert sorted(qa["failures"]) == seqs
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        UAVid3D(work / "dataset", split="all")
    assert any(issubclass(x.category, GeometryQaWarning) and "tiny-a" in str(x.message) for x in w)


def test_cli_exits_1_with_one_line_per_failing_sequence(tiny_reference, tiny_world, tmp_path):
    import yaml

    wd, _ = tiny_reference
    work = tmp_path / "w"
    shutil.copytree(wd, work)
    data = yaml.safe_load(TINY_RECIPE.read_text())
    data["georef"]["qa"] = {"lidar_offset_m": 1e-4}
    data["scenes"] = [s for s in data["scenes"] if s["scene"] == "tiny-a"]
    rp = tmp_path / "strict.yaml"
    rp.write_text(yaml.safe_dump(data))
    p = run_cli("build", rp, "--inputs", tiny_world, "--workdir", work, "--until", "sparse")
    assert p.returncode == 1, p.stderr
    qa_lines = [ln for ln in p.stderr.splitlines() if "QA failed" in ln]
    seqs = sorted(json.loads((work / "build" / "tiny-a" / "georeg" / "georeg.json").read_text())["qa"]["sequences"])
    assert seqs and [ln.split("QA failed: ")[1].split(":")[0] for ln in qa_lines] == seqs
    assert "Traceback" not in p.stderr


def test_frames_csv_carries_each_frames_quality(tiny_reference, tiny_world):
    """Published frames.csv: the geometry quality columns, equal to the georeg figures, and the
    GCP reprojection small where the poses are right."""
    from uavid3d.store import QUALITY_COLUMNS, read_scene

    wd, _ = tiny_reference
    scene = read_scene(wd / "dataset" / "tiny-a")
    header = (wd / "dataset" / "tiny-a" / "frames.csv").read_text().splitlines()[0].split(",")
    assert all(c in header for c in QUALITY_COLUMNS)
    geo = json.loads((wd / "build" / "tiny-a" / "georeg" / "georeg.json").read_text())
    fq = geo["frame_quality"]
    for f in scene.frames:
        q = fq[f"{f.sequence}/{f.frame_id}.png"]
        for k in QUALITY_COLUMNS:
            if q[k] is None:
                assert np.isnan(f.quality[k])
            else:
                assert f.quality[k] == pytest.approx(q[k], rel=1e-12)
    px = [f.quality["gcp_reproj_px"] for f in scene.frames if np.isfinite(f.quality["gcp_reproj_px"])]
    assert px and np.median(px) < 2.0
    dxy = [f.quality["flightlog_dxy_m"] for f in scene.frames]
    assert np.all(np.isfinite(dxy)) and max(dxy) < 10.0


def test_refusal_crosses_process_boundaries():
    """The demo builds presets in worker processes: the refusal must unpickle with its lines."""
    import pickle

    from uavid3d.builder.pipeline import QaRefused

    e = pickle.loads(pickle.dumps(QaRefused("hilly-mixed-a", "georeg", ["seq1: SfM->LiDAR offset up to 0.41 m"])))
    assert isinstance(e, QaRefused) and e.lines == ["seq1: SfM->LiDAR offset up to 0.41 m"]
    assert "hilly-mixed-a: georeg failed the quality gate" in str(e)


def test_camera_sigma_is_the_spread_of_the_gcp_held_similarity():
    """``camera_sigma``'s linearised figure against a Monte Carlo of the thing it describes:
    noisy GCP observations (0.7 px), the model's similarity re-solved from them each time
    (nonlinear least squares, scipy), the camera centres' RMS displacement. Within 15 %."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from uavid3d.builder.georeg_qa import QaInputs, camera_sigma

    rec = synthetic_reconstruction(6, 200, seed=3)
    ids = sorted(rec.reg_image_ids())
    pts = [p for p in sorted(rec.points3D) if rec.points3D[p].track.length() >= 3][:5]
    X = np.array([rec.points3D[p].xyz for p in pts])
    obs = [(k, iid) for k in range(len(pts)) for iid in ids if rec.images[iid].project_point(X[k]) is not None]
    true_uv = np.array([rec.images[iid].project_point(X[k]) for k, iid in obs])
    Rs = np.array([rec.images[i].cam_from_world().rotation.matrix() for i in ids])
    ts = np.array([rec.images[i].cam_from_world().translation for i in ids])
    at = {iid: j for j, iid in enumerate(ids)}
    c = X.mean(0)

    def project(xi):  # the model moved by S(xi) = the GCPs moved by S^-1, about c
        R, s = Rotation.from_rotvec(xi[:3]).as_matrix(), np.exp(xi[6])
        Xi = (X - c - xi[3:6]) @ R / s + c
        out = []
        for k, iid in obs:
            p = Rs[at[iid]] @ Xi[k] + ts[at[iid]]
            out.append([300.0 * p[0] / p[2] + 160.0, 300.0 * p[1] / p[2] + 120.0])
        return np.array(out)

    rng = np.random.default_rng(0)
    C = np.array([rec.images[i].projection_center() for i in ids])
    moves, sig = [], []
    for _ in range(300):
        uv = true_uv + rng.normal(0, 0.7, true_uv.shape)
        q = QaInputs(np.zeros((0, 3)), np.zeros((0, 3)), None,
                     gcps={f"g{k}": [(uv[j], iid, X[k]) for j, (kk, iid) in enumerate(obs) if kk == k] for k in range(len(pts))})  # fmt: skip
        sig.append([camera_sigma(rec, q)[rec.images[i].name] for i in ids])
        xi = least_squares(lambda x, uv=uv: (project(x) - uv).ravel(), np.zeros(7), x_scale=1e-3).x
        R, s = Rotation.from_rotvec(xi[:3]).as_matrix(), np.exp(xi[6])
        moves.append(np.linalg.norm(s * (C - c) @ R.T + c + xi[3:6] - C, axis=1))
    mc = np.sqrt(np.mean(np.square(moves), axis=0))
    pred = np.mean(sig, axis=0)
    assert np.all(np.abs(pred / mc - 1) < 0.15), (pred, mc)
    assert mc.max() > 1e-3  # the GCPs do leave the cameras some freedom


def test_camera_sigma_needs_three_gcps():

    from uavid3d.builder.georeg_qa import QaInputs, camera_sigma

    rec = synthetic_reconstruction(4, 50)
    ids = sorted(rec.reg_image_ids())
    X = [rec.points3D[p].xyz for p in sorted(rec.points3D)[:2]]
    q = QaInputs(np.zeros((0, 3)), np.zeros((0, 3)), None,
                 gcps={f"g{k}": [(rec.images[i].project_point(x), i, x) for i in ids[:2]] for k, x in enumerate(X)})
    assert camera_sigma(rec, q) == {}


def test_the_lidar_offset_is_measured_on_well_triangulated_points():
    """``well_triangulated`` against its definition (the widest angle between two rays of a
    track, computed here pair by pair), and the per-frame LiDAR offset: measured on the wide
    points where a frame has ``MIN_POINTS`` of them, so that points seen under narrow angles
    (moved 2 cm off the LiDAR here) do not move it; a frame with too few wide points keeps
    the median of all its points."""
    from scipy.spatial import cKDTree

    from uavid3d.builder import georeg_qa
    from uavid3d.builder.georeg_qa import QaInputs, residuals, well_triangulated

    rec = synthetic_reconstruction(8, 600, seed=5)
    ids = np.array(sorted(rec.points3D))
    C = {i: rec.images[i].projection_center() for i in rec.reg_image_ids()}

    def widest(p):
        X = rec.points3D[int(p)].xyz
        r = [(X - C[el.image_id]) / np.linalg.norm(X - C[el.image_id]) for el in rec.points3D[int(p)].track.elements]
        return max(np.degrees(np.arccos(np.clip(a @ b, -1, 1))) for a in r for b in r)

    ang = np.array([widest(p) for p in ids])
    lim = float(np.quantile(ang, 0.6))  # 60 % narrow: most frames' median moves
    wide = well_triangulated(rec, ids, lim)
    np.testing.assert_array_equal(wide, ang >= lim - 1e-9)
    assert well_triangulated(rec, ids, 0.0).all()
    lidar = np.array([rec.points3D[int(p)].xyz for p in ids])
    for p in ids[~wide]:
        rec.points3D[int(p)].xyz = rec.points3D[int(p)].xyz + [0.0, 0.0, 0.02]
    names = {rec.images[i].name for i in rec.reg_image_ids()}
    q = QaInputs(lidar, np.tile([0.0, 0.0, 1.0], (len(ids), 1)), cKDTree(lidar), point_ids=ids,
                 sequence_of=dict.fromkeys(names, "seq1"))  # fmt: skip
    _, plain = residuals(rec, q)
    _, strong = residuals(rec, dataclasses.replace(q, strong=wide))
    seen = {rec.images[i].name: [k for k, p in enumerate(ids) if any(el.image_id == i for el in rec.points3D[int(p)].track.elements)]
            for i in rec.reg_image_ids()}  # fmt: skip
    for name, ks in seen.items():
        n_wide = int(wide[ks].sum())
        expect_all = float(np.median(np.where(wide[ks], 0.0, 0.02)))
        assert plain[name]["lidar_offset_m"] == pytest.approx(expect_all, abs=1e-9)
        if n_wide >= georeg_qa.MIN_POINTS:
            assert strong[name]["lidar_offset_m"] == pytest.approx(0.0, abs=1e-9) and strong[name]["points"] == n_wide
        else:
            assert strong[name]["lidar_offset_m"] == pytest.approx(expect_all, abs=1e-9)
    assert any(plain[n]["lidar_offset_m"] > 0.01 for n in seen)  # the narrow points did move it
    assert all(int(wide[ks].sum()) >= georeg_qa.MIN_POINTS for ks in seen.values())  # and not these


def test_a_frame_the_gcps_disagree_with_is_refused_by_name():
    """``gcp_frame_px``: GCPs observed at 0.7 px noise by every frame of a model; one camera
    moved after the fact (as the last frames of a pass that curl away) reprojects them pixels
    off, and the gate names that frame; the untouched model passes the bound."""
    import pycolmap

    from uavid3d.builder.georeg_qa import QaInputs, gate, residuals

    rec = synthetic_reconstruction(8, 300, seed=2)
    ids = sorted(rec.reg_image_ids())
    rng = np.random.default_rng(0)
    X = np.array([rec.points3D[p].xyz for p in sorted(rec.points3D)[:6]])
    gcps = {f"g{k}": [(rec.images[i].project_point(x) + rng.normal(0, 0.7, 2), i, x) for i in ids
                      if rec.images[i].project_point(x) is not None] for k, x in enumerate(X)}  # fmt: skip
    names = {rec.images[i].name for i in ids}
    q = QaInputs(np.zeros((0, 3)), np.zeros((0, 3)), None, gcps=gcps, sequence_of=dict.fromkeys(names, "seq1"))
    per, frames = residuals(rec, q)
    assert per["seq1"]["gcp_frame_px_max"] < 2.5
    assert not [ln for ln in gate(per, {})["seq1"] if "GCP reprojection" in ln]
    bad = rec.images[ids[3]]
    T = bad.cam_from_world()
    rec.frames[bad.frame_id].set_cam_from_world(bad.camera_id, pycolmap.Rigid3d(T.rotation, T.translation + [0.05, 0.0, 0.0]))
    per, frames = residuals(rec, q)
    assert frames[bad.name]["gcp_reproj_px"] > 2.5
    lines = [ln for ln in gate(per, {})["seq1"] if "GCP reprojection" in ln]
    assert lines == [f"{bad.name}: GCP reprojection {frames[bad.name]['gcp_reproj_px']:.2f} px > 2.5 px"]
    assert not [ln for ln in gate(per, {"gcp_frame_px": 1e3})["seq1"] if "GCP reprojection" in ln]

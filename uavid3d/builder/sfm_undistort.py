"""The sfm stage's undistort step (self-calibrated cameras only, :mod:`.sfm` step 4): COLMAP's
undistortion of the kept model and its images, resized to the output size."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .common import native_log

__all__ = ["undistort_task"]


def undistort_task(model_dir: str, image_dir: str, out_dir: str, out_hw, log: str) -> dict:
    """Undistort the kept model (``model_dir``, self-calibrated) and its images with COLMAP,
    resize to the output size (K and keypoints scaled by the same factors) and write
    ``out_dir/model`` and ``out_dir/images``. Reruns from scratch: its input is never touched."""
    import cv2
    import pycolmap

    from .frames import _write_png

    tmp = Path(out_dir) / "_undistorted"
    shutil.rmtree(tmp, ignore_errors=True)
    with native_log(log):
        pycolmap.undistort_images(str(tmp), model_dir, image_dir, output_type="COLMAP", num_threads=1)
    rec = pycolmap.Reconstruction(str(tmp / "sparse"))
    H, W = out_hw
    src = pycolmap.Reconstruction(model_dir)
    distorted = {int(cid): {"model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
                            "params": [float(p) for p in cam.params]} for cid, cam in src.cameras.items()}  # fmt: skip
    scale = {}
    for cid, cam in rec.cameras.items():
        scale[cid] = (W / cam.width, H / cam.height)
        cam.rescale(W, H)  # pycolmap scales focal lengths and principal point
    for im in rec.images.values():
        sx, sy = scale[im.camera_id]
        for p in im.points2D:
            p.xy = np.array([p.xy[0] * sx, p.xy[1] * sy])
        img = cv2.imread(str(tmp / "images" / im.name), cv2.IMREAD_COLOR)
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
        _write_png(Path(out_dir) / "images" / im.name, cv2.cvtColor(img, cv2.COLOR_BGR2RGB), 3)
    final = Path(out_dir) / "model"
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir()
    rec.write_binary(str(final))
    shutil.rmtree(tmp)
    return {"distorted_cameras": distorted}

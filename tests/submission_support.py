"""Helpers shared by the submission tests (not fixtures: those are in conftest.py)."""

from __future__ import annotations

import io

import numpy as np

from uavid3d import PROTOCOL_VERSION

H, W = 24, 48
META = {"method": "test-method", "model": "Depth Anything", "prediction_kind": "relative-disparity",
        "scaling": ["reference-lsq", "camera-height"], "protocol_version": PROTOCOL_VERSION}  # fmt: skip


def npy_bytes(a, **kw) -> bytes:
    b = io.BytesIO()
    np.save(b, a, **kw)
    return b.getvalue()


def check_refused(report, *needles):
    """Refused, and each needle appears in the one report."""
    assert not report.ok
    text = report.text()
    assert "nothing is scored" in text
    for n in needles:
        assert n in text, f"{n!r} not in:\n{text}"

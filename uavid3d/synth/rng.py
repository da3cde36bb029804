"""Named, seeded random streams: one ``numpy.random.Generator`` per purpose, so that adding a
random draw in one stage never changes what another stage draws (same seed, same bytes)."""

from __future__ import annotations

import zlib

import numpy as np

__all__ = ["stream"]


def stream(seed: int, *names: object) -> np.random.Generator:
    """Generator for ``seed`` and a path of names (strings or ints), e.g.
    ``stream(0, "frame", "seq1", 7)``. Names are hashed with CRC32 (stable across runs and
    Python versions, unlike ``hash``)."""
    key = tuple(zlib.crc32(str(n).encode()) for n in names)
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=key))

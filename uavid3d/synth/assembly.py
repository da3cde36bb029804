"""The world under construction: one mesh accumulator for both epochs, the colour and texture
parameters of every part, and the records of the objects (what ``world.json`` lists). The
placement modules (:mod:`.buildings`, :mod:`.vegetation`, :mod:`.vehicles`) add to it."""

from __future__ import annotations

import numpy as np

from .meshes import MAP_FRAME, MeshAccumulator, frames_for_quads, quads
from .presets import Preset
from .terrain import Terrain
from .textures import srgb_to_linear

__all__ = ["Assembly"]


class Assembly:
    """Parts, objects and meshes of one world as they are placed."""

    def __init__(self, preset: Preset, seed: int, terrain: Terrain, acc: MeshAccumulator):
        self.p = preset
        self.seed = seed
        self.terrain = terrain
        self.acc = acc
        self.colors: list = []
        self.params: list = []
        self.objects: list[dict] = []

    def part(self, color, param=(0, 0, 0, 0)) -> int:
        """A new part (sRGB colour, texture parameters); returns its id."""
        self.colors.append(list(srgb_to_linear(color)))
        self.params.append(list(param))
        return len(self.colors) - 1

    def obj(self, kind, epochs, change, bbox):
        """Record an object (kind, the epochs it exists in, its change, bbox); returns its id."""
        oid = len(self.objects)
        self.objects.append({"id": oid, "kind": kind, "epochs": sorted(epochs), "change": change,
                             "bbox": [float(v) for v in bbox]})  # fmt: skip
        return oid

    def h(self, x, y):
        """Terrain height at (x, y)."""
        return self.terrain.height(np.asarray(x, float), np.asarray(y, float))

    def quads(self, corners, mat, part, epochs, mapping=MAP_FRAME):
        """Add quads (Q, 4, 3) of one material and part, with their texture frames."""
        corners = np.asarray(corners, float).reshape(-1, 4, 3)
        if len(corners) == 0:
            return
        V, F = quads(corners)
        o, tu, tv = frames_for_quads(corners)
        self.acc.add(V, F, mat, obj=part, mapping=mapping, origin=o, tu=tu, tv=tv, epochs=epochs)

    def part_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) linear RGB and (P, 4) parameters of every part, float32."""
        return (np.array(self.colors, np.float32).reshape(-1, 3),
                np.array(self.params, np.float32).reshape(-1, 4))  # fmt: skip

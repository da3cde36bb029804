"""The synthetic world: georeferenced terrain, roads, buildings, trees, vehicles, a lake, ground
cover and GCP targets, in two epochs (``video`` and the older ``lidar``), as triangle meshes in
open3d ``RaycastingScene`` s. Conventions: ``docs/conventions.md``.

World frame: projected CRS coordinates (``geo.crs``) minus ``global_shift`` (x, y rounded to
100 m; z not shifted), z up, heights orthometric in ``geo.vertical_datum``.

Ground truth accessors:

* :meth:`World.surface_height` - exact height of the terrain mesh (DTM) at (x, y);
* :meth:`World.raycast` / :meth:`World.dsm_height` - hits on the full scene of an epoch;
* :meth:`World.to_lonlat` / :meth:`World.from_lonlat` / :meth:`World.to_projected`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import materials as M
from .areas import Area
from .assembly import Assembly
from .flight import plan_horizontal, view_reach
from .meshes import MAP_XY, MeshAccumulator, MeshArrays
from .populate import populate
from .presets import Preset
from .rng import stream
from .roads import ROAD_COUNTRY, ROAD_MAIN, ROAD_TRACK, Roads, layout_roads
from .terrain import HeightField, Terrain, add_lake, make_heightfield, make_terrain
from .textures import hash01

__all__ = ["World", "build_world", "Area", "Roads"]


# -- the world ---------------------------------------------------------------------------------
@dataclass
class World:
    preset: Preset
    seed: int
    global_shift: tuple[float, float, float]
    heightfield: HeightField
    terrain: Terrain
    roads: Roads
    areas: list[Area]
    plans: dict  # sequence name -> horizontal plan (see flight.plan_horizontal)
    acc: MeshAccumulator
    part_color: np.ndarray  # (P, 3) linear RGB
    part_param: np.ndarray  # (P, 4)
    objects: list[dict]
    lakes: list[dict]
    field_frame: dict
    gcps: list[dict] = field(default_factory=list)
    _meshes: dict = field(default_factory=dict)
    _scenes: dict = field(default_factory=dict)
    _transformers: dict = field(default_factory=dict)

    # -- georeferencing ----------------------------------------------------------------------
    @property
    def crs(self) -> str:
        return self.preset.geo.crs

    def _tf(self, src, dst):
        key = (src, dst)
        if key not in self._transformers:
            from pyproj import Transformer

            self._transformers[key] = Transformer.from_crs(src, dst, always_xy=True)
        return self._transformers[key]

    def to_projected(self, x, y):
        return np.asarray(x) + self.global_shift[0], np.asarray(y) + self.global_shift[1]

    def to_lonlat(self, x, y):
        E, N = self.to_projected(x, y)
        return self._tf(self.crs, "EPSG:4326").transform(E, N)

    def from_lonlat(self, lon, lat):
        E, N = self._tf("EPSG:4326", self.crs).transform(lon, lat)
        return np.asarray(E) - self.global_shift[0], np.asarray(N) - self.global_shift[1]

    # -- geometry ----------------------------------------------------------------------------
    def surface_height(self, x, y) -> np.ndarray:
        """Exact terrain (DTM, bare ground) height at world (x, y); NaN outside the grid."""
        return self.terrain.height(x, y)

    def mesh(self, epoch: str = "video", *, vegetation: bool = True) -> MeshArrays:
        key = (epoch, vegetation)
        if key not in self._meshes:
            excl = () if vegetation else M.VEGETATION
            self._meshes[key] = self.acc.build(epoch, exclude_mats=excl)
        return self._meshes[key]

    def scene(self, epoch: str = "video", *, vegetation: bool = True):
        import open3d as o3d

        key = (epoch, vegetation)
        if key not in self._scenes:
            m = self.mesh(epoch, vegetation=vegetation)
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(m.V.astype(np.float32)),
                             o3d.core.Tensor(m.F.astype(np.uint32)))  # fmt: skip
            self._scenes[key] = sc
        return self._scenes[key]

    def raycast(self, origins, dirs, epoch: str = "video", *, vegetation: bool = True):
        """Cast rays (N, 3) + (N, 3); returns t (inf = miss), triangle id (-1), barycentric
        (N, 2) and the flat normal (N, 3). Directions need not be unit: ``t`` is in units of
        the direction's length."""
        import open3d as o3d

        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        out = self.scene(epoch, vegetation=vegetation).cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = out["t_hit"].numpy()
        prim = out["primitive_ids"].numpy().astype(np.int64)
        prim[~np.isfinite(t)] = -1
        return t, prim, out["primitive_uvs"].numpy(), out["primitive_normals"].numpy()

    def occluded(self, origins, dirs, tfar=np.inf, epoch="video") -> np.ndarray:
        import open3d as o3d

        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        return (
            self.scene(epoch)
            .test_occlusions(o3d.core.Tensor.from_numpy(rays), tfar=float(tfar))
            .numpy()
            .astype(bool)
        )

    def dsm_height(self, x, y, epoch: str = "video"):
        """Height of the first surface seen from straight above (roofs, canopy, water) and its
        material."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        top = float(np.nanmax(self.terrain.H)) + 500.0
        o = np.c_[x, y, np.full(len(x), top)]
        d = np.tile([0.0, 0.0, -1.0], (len(x), 1))
        t, prim, _, _ = self.raycast(o, d, epoch)
        mat = np.where(prim >= 0, self.mesh(epoch).mat[np.maximum(prim, 0)], M.SKY)
        return top - t.astype(np.float64), mat

    # -- ground cover ------------------------------------------------------------------------
    def classify_ground(self, x, y, z=None):
        """Ground material of terrain points plus the per-point frames the textures need."""
        n = len(x)
        mat = np.zeros(n, np.uint8)
        seg, across, along, hw, sw, kind = self.roads.query(x, y)
        aa = np.abs(across)
        on_road = (seg >= 0) & (aa <= hw)
        on_walk = (seg >= 0) & ~on_road & (aa <= hw + sw)
        mat[on_road] = np.where(kind[on_road] == ROAD_TRACK, M.TRACK, M.ASPHALT)
        mat[on_walk] = M.SIDEWALK
        # the cover rasters of the areas (code 0 = the area's default), else fields
        lot_u = np.zeros(n)
        lot_v = np.zeros(n)
        lot_angle = np.zeros(n)
        for ar in self.areas:
            s = np.flatnonzero(ar.contains(x, y))
            if len(s) == 0:
                continue
            u, v = ar.local(x[s], y[s])
            lot_u[s], lot_v[s] = u, v
            lot_angle[s] = ar.angle
            dflt = M.MEADOW if ar.spec.default_cover == "meadow" else M.FIELD
            free = mat[s] == 0
            c = ar.cover_at(x[s], y[s])
            c = np.where((c == 0) | (c == 255), dflt, c)
            mat[s] = np.where(free, c, mat[s])
        mat[mat == 0] = M.FIELD
        # shore: sand/mud where the terrain is just above a lake
        if z is not None:
            for lk in self.lakes:
                near = (mat != M.ASPHALT) & (z < lk["level"] + 0.45)
                near &= np.hypot(x - lk["cx"], y - lk["cy"]) < 1.6 * lk["R"]
                mat[near] = M.SAND
        gcp_q = np.zeros(n)
        for g in self.gcps:
            dx, dy = x - g["x"], y - g["y"]
            c, s_ = np.cos(g["angle"]), np.sin(g["angle"])
            a, b = c * dx + s_ * dy, -s_ * dx + c * dy
            h2 = g["size"] / 2
            inside = (np.abs(a) <= h2) & (np.abs(b) <= h2)
            if np.any(inside):
                mat[inside] = M.GCP_TARGET
                gcp_q[inside] = ((a[inside] >= 0) == (b[inside] >= 0)).astype(float)
        # field parcels: analytic, so their edges are sharp at any resolution
        crop = np.zeros(n, np.int64)
        row_t = np.zeros(n)
        row_period = np.ones(n)
        fs = np.flatnonzero(mat == M.FIELD)
        if len(fs):
            ff = self.field_frame
            ca, sa = np.cos(ff["angle"]), np.sin(ff["angle"])
            fu = ca * x[fs] + sa * y[fs]
            fv = -sa * x[fs] + ca * y[fs]
            iu = np.floor(fu / ff["lu"])
            iv = np.floor((fv + hash01(iu, 0, 21) * ff["lv"]) / ff["lv"])
            crop[fs] = np.minimum((hash01(iu, iv, 22) * 6).astype(np.int64), 5)
            row_t[fs] = np.where(hash01(iu, iv, 23) > 0.5, fu, fv)
            row_period[fs] = 0.45 + 0.35 * hash01(iu, iv, 24)
        off = seg < 0
        road = {"across": np.where(off, lot_v, across), "along": np.where(off, lot_u, along),
                "hw": hw, "sw": sw,
                "marked": np.isin(kind, (ROAD_MAIN, ROAD_COUNTRY)).astype(np.float32)}  # fmt: skip
        parcel = {"crop": crop, "row_t": row_t, "row_period": row_period, "lot_u": lot_u,
                  "lot_v": lot_v, "lot_angle": lot_angle, "gcp_q": gcp_q}  # fmt: skip
        return mat, road, parcel

    def ground_ao(self, x, y):
        """Ambient occlusion (0..1) of ground points next to buildings and hedges."""
        ao = np.ones(len(x), np.float32)
        for ar in self.areas:
            inside = ar.contains(x, y)
            if np.any(inside):
                s = np.flatnonzero(inside)
                ao[s] = ar.ao_at(x[s], y[s])
        return ao

    # -- bookkeeping -------------------------------------------------------------------------
    def area(self, name: str) -> Area:
        for a in self.areas:
            if a.spec.name == name:
                return a
        raise KeyError(name)

    def epoch_changes(self) -> list[dict]:
        return [
            {k: o[k] for k in ("id", "kind", "change", "epochs", "bbox")}
            for o in self.objects
            if o["change"] != "none"
        ]

    def describe(self) -> dict:
        x0, y0, x1, y1 = self.terrain.extent
        return {
            "terrain": {"extent": [x0, y0, x1, y1], "grid_m": self.terrain.step,
                        "n_triangles": int(2 * (self.terrain.nx - 1) * (self.terrain.ny - 1))},
            "areas": [{"name": a.spec.name, "center": [a.cx, a.cy], "half_size_m": a.half,
                       "grid_angle_deg": float(np.degrees(a.angle)),
                       "forests": [list(map(float, f)) for f in a.forests]} for a in self.areas],
            "roads": {"n_segments": int(self.roads.n)},
            "lakes": [{k: (float(v) if np.isscalar(v) else np.asarray(v).tolist()) for k, v in lk.items()}
                      for lk in self.lakes],
            "objects": {k: sum(1 for o in self.objects if o["kind"] == k)
                        for k in sorted({o["kind"] for o in self.objects})},
            "mesh_triangles": {"video": int(self.mesh("video").n_triangles),
                               "lidar": int(self.mesh("lidar").n_triangles)},
            "field_frame": {k: float(v) for k, v in self.field_frame.items()},
        }  # fmt: skip


# -- building the world ------------------------------------------------------------------------
def _global_shift(preset: Preset):
    from pyproj import Transformer

    tf = Transformer.from_crs("EPSG:4326", preset.geo.crs, always_xy=True)
    E, N = tf.transform(preset.geo.lon, preset.geo.lat)
    return (float(np.round(E, -2)), float(np.round(N, -2)), 0.0), (E, N)


def build_world(preset: Preset, seed: int = 0) -> World:
    """Everything but the GCP targets (those need the camera poses: :func:`place_gcps`)."""
    shift, (E, N) = _global_shift(preset)
    areas = _place_areas(preset, (E - shift[0], N - shift[1]), stream(seed, "layout"))
    plans = _plan_flights(preset, areas, seed)
    hf, lakes = make_heightfield(preset.terrain, areas, stream(seed, "terrain"))
    terrain = make_terrain(hf, areas, preset.terrain.grid_m, 150.0 + preset.gdem.margin_m)
    acc = MeshAccumulator()
    V, F, VN = terrain.mesh()
    acc.add(V, F, M.TERRAIN, mapping=MAP_XY, VN=VN)
    for lk in lakes:
        add_lake(acc, hf, terrain, lk)
    b = Assembly(preset, seed, terrain, acc)
    roads = layout_roads(areas, seed)
    roads.build_bins(terrain.extent)
    for ar in areas:
        paths = [plans[s.name]["xy"] for s in preset.sequences if s.area == ar.spec.name]
        populate(b, ar, roads, lakes, np.concatenate(paths) if paths else np.zeros((0, 2)))
    colors, params = b.part_arrays()
    return World(preset, seed, shift, hf, terrain, roads, areas, plans, acc, colors, params,
                 b.objects, lakes, _field_frame(areas, seed))  # fmt: skip


def _place_areas(preset: Preset, center, rng) -> list[Area]:
    """The areas around the preset's centre (world frame), each with a street-grid angle."""
    areas = []
    for spec in preset.areas:
        ang = float(rng.uniform(0, np.pi / 2))
        areas.append(Area(spec, center[0] + spec.offset_m[0], center[1] + spec.offset_m[1], ang,
                          spec.half_size_m))  # fmt: skip
    return areas


def _plan_flights(preset: Preset, areas: list[Area], seed: int) -> dict:
    """Horizontal flight plans per sequence; they decide how far an area's content must reach
    (grows ``Area.half``)."""
    plans = {}
    for s in preset.sequences:
        ar = next(a for a in areas if a.spec.name == s.area)
        plans[s.name] = plan_horizontal(s, (ar.cx, ar.cy), ar.angle, stream(seed, "flight", s.name))
        reach = view_reach(s, preset.camera)
        xy = plans[s.name]["xy"]
        need = np.max(np.abs(xy - [ar.cx, ar.cy])) + reach
        ar.half = float(max(ar.half, need))
    return plans


def _field_frame(areas: list[Area], seed: int) -> dict:
    """Orientation and parcel sizes of the field pattern (analytic, see classify_ground)."""
    ff_rng = stream(seed, "fields")
    return {"angle": float(areas[0].angle + ff_rng.uniform(-0.3, 0.3)),
            "lu": float(ff_rng.uniform(90, 160)), "lv": float(ff_rng.uniform(28, 60))}  # fmt: skip

"""Named presets of the synthetic world, modelled on the paper's four test scenes (see
``docs/conventions.md`` for units and frames).

* ``flat-urban``   UAVid Germany: flat suburb with gabled houses and blocks, 45 deg pitch,
                   40-50 m AGL; two sequences over area ``a`` (forward flight + orbit) and one
                   over area ``b`` 1.6 km away. LiDAR in ETRS89 / UTM 32N with DHHN2016 heights.
* ``hilly-mixed``  UFO Depth Oveselu: rolling hills (slopes of 10-20 deg), a village, fields and
                   forest patches.
* ``flat-shallow`` UFO Depth Chilia: flat delta village and fields seen at a shallow pitch, depths
                   of 50-250 m (``depth_range`` 50-250).
* ``hilly-lake``   WildUAV: low flight over hills, a lake, forest and meadows, few buildings.
* ``tiny``         a small flat-urban world at 96x192 px and 4 frames per sequence for unit tests.

Every number of a preset lands in ``world.json``; ``generate(..., frames=, size=)`` override the
frame count of each sequence and the image size.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

__all__ = [
    "GeoSpec",
    "TerrainSpec",
    "AreaSpec",
    "SequenceSpec",
    "CameraSpec",
    "LidarSpec",
    "GdemSpec",
    "GcpSpec",
    "FlightLogSpec",
    "RenderSpec",
    "Preset",
    "PRESETS",
    "get_preset",
    "preset_to_dict",
]


@dataclass(frozen=True)
class GeoSpec:
    """Georeferencing. ``lat``/``lon`` is the centre of area ``a``; ``crs`` is the projected CRS
    of the world (and of the LiDAR and GCPs); heights in the world are orthometric in
    ``vertical_datum``; ellipsoidal (WGS84) = orthometric + ``geoid_offset_m``."""

    lat: float
    lon: float
    crs: str  # horizontal projected CRS, e.g. "EPSG:25832"
    vertical_crs: str  # EPSG code of the orthometric height system, e.g. "EPSG:7837"
    vertical_datum: str  # its name, e.g. "DHHN2016"
    geoid_offset_m: float  # geoid undulation N: h_ellipsoidal = H_orthometric + N


@dataclass(frozen=True)
class TerrainSpec:
    base_height_m: float = 40.0
    hill_amplitude_m: float = 1.0  # amplitude of the large hills
    hill_wavelength_m: float = 500.0
    roughness_m: float = 0.25  # small undulations (tens of metres)
    grid_m: float = 4.0  # vertex spacing of the terrain mesh


@dataclass(frozen=True)
class AreaSpec:
    """One flight area. ``layout``: ``grid`` (suburb with a street grid), ``village`` (winding
    roads, houses along them), ``rural`` (straight country roads, sparse houses), ``wild``
    (tracks, cabins, forest)."""

    name: str
    offset_m: tuple[float, float] = (0.0, 0.0)  # centre relative to area "a"'s centre
    half_size_m: float = 350.0  # content half extent (grown to cover the views)
    layout: str = "grid"
    settlement_m: float = 260.0  # half size / radius of the built-up part
    block_m: float = 85.0  # street spacing (grid) or house spacing scale
    house_prob: float = 0.85  # chance that a lot along a street gets a house
    large_building_prob: float = 0.07
    garden_trees_per_ha: float = 28.0
    forest_patches: int = 2
    forest_radius_m: float = 60.0
    forest_trees_per_ha: float = 110.0
    conifer_frac: float = 0.25
    field_trees_per_ha: float = 0.3
    parked_car_prob: float = 0.28  # per 6.5 m street slot
    lake: bool = False
    lake_radius_m: float = 110.0
    default_cover: str = "fields"  # ground outside the settlement: "fields" or "meadow"


@dataclass(frozen=True)
class SequenceSpec:
    """A UAVid-like video sequence, sampled at ``fps``. ``kind``: ``forward`` (straight flight
    with a gentle curve, camera looking ahead) or ``orbit`` (circle around a ground point,
    camera looking at it)."""

    name: str
    area: str
    kind: str = "forward"
    frames: int = 30
    agl_m: float = 45.0
    pitch_deg: float = 45.0
    speed_mps: float = 5.0
    fps: float = 2.0
    heading_deg: float | None = None  # None: along the street grid (random sign)
    offset_m: tuple[float, float] = (0.0, 0.0)  # path centre relative to the area centre
    curve_deg: float = 12.0  # total heading change of a forward flight
    jitter_deg: float = 0.35  # smooth gimbal wobble (pitch, roll, yaw)


@dataclass(frozen=True)
class CameraSpec:
    hfov_deg: float = 72.0
    size: tuple[int, int] = (512, 1024)  # (H, W)
    # OpenCV (k1, k2, p1, p2) of the raw video frames; None = undistorted pinhole frames.
    distortion: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class LidarSpec:
    """Airborne laser scan of an older epoch (ASPRS classes 2 ground, 5 vegetation, 6 building,
    9 water, 1 unclassified for vehicles)."""

    density_per_m2: float = 4.0
    flying_height_m: float = 900.0
    max_scan_angle_deg: float = 20.0
    strip_overlap: float = 0.3
    range_noise_m: float = 0.025
    horizontal_noise_m: float = 0.05
    veg_last_return_prob: float = 0.45  # chance that a canopy pulse also gives a ground return
    tile_size_m: float = 1000.0
    formats: tuple[str, ...] = ("laz",)
    years_before_video: float = 4.0
    new_building_frac: float = 0.10  # buildings in the video missing from the LiDAR
    removed_building_frac: float = 0.05  # buildings in the LiDAR demolished before the video
    new_tree_frac: float = 0.15
    removed_tree_frac: float = 0.08
    tree_growth: float = 0.85  # LiDAR-epoch size of the other trees, relative to the video


@dataclass(frozen=True)
class GdemSpec:
    """TanDEM-X-like 30 m EDEM crop: EPSG:4326, latitude spacing 1", longitude spacing by
    latitude band (1" < 50 deg, 1.5" 50-60 deg, ...), heights WGS84 ellipsoidal, float32 with
    nodata -32767, pixel-is-point. A surface model: each post is the footprint mean of
    ``terrain + response * (surface - terrain)`` (``response`` per class) plus Gaussian noise."""

    noise_m: float = 1.5
    building_response: float = 0.6
    vegetation_response: float = 0.4
    margin_m: float = 150.0
    samples_per_post: int = 5  # per axis, for the footprint mean


@dataclass(frozen=True)
class GcpSpec:
    per_area: int = 6
    target_size_m: float = 1.0
    pixel_noise_px: float = 0.7
    min_views: int = 3


@dataclass(frozen=True)
class FlightLogSpec:
    """GPS-like log: horizontal noise (white + a slow random-walk bias), an ellipsoidal GPS
    altitude with a constant bias, and a barometric height above the take-off point."""

    gps_sigma_m: float = 0.8
    gps_walk_m: float = 0.3  # random-walk step per record
    alt_bias_sigma_m: float = 3.0
    alt_sigma_m: float = 0.6
    baro_sigma_m: float = 0.12


@dataclass(frozen=True)
class RenderSpec:
    sun_elevation_deg: float = 42.0
    sun_azimuth_deg: float = 150.0  # clockwise from north
    visibility_m: float = 6000.0  # haze
    sensor_noise: float = 1.2  # std of the 8-bit sensor noise
    blur_px: float = 0.55  # lens PSF sigma


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    geo: GeoSpec
    terrain: TerrainSpec
    areas: tuple[AreaSpec, ...]
    sequences: tuple[SequenceSpec, ...]
    camera: CameraSpec = field(default_factory=CameraSpec)
    lidar: LidarSpec = field(default_factory=LidarSpec)
    gdem: GdemSpec = field(default_factory=GdemSpec)
    gcp: GcpSpec = field(default_factory=GcpSpec)
    flightlog: FlightLogSpec = field(default_factory=FlightLogSpec)
    render: RenderSpec = field(default_factory=RenderSpec)
    depth_range: tuple[float, float] = (30.0, 150.0)
    predictions: tuple[str, ...] = ("da-like", "ssl-like")

    def with_overrides(self, *, frames: int | None = None, size=None) -> Preset:
        p = self
        if frames is not None:
            if int(frames) < 2:
                raise ValueError(f"frames must be >= 2, got {frames}")
            p = replace(p, sequences=tuple(replace(s, frames=int(frames)) for s in p.sequences))
        if size is not None:
            h, w = (int(v) for v in size)
            if h < 16 or w < 16:
                raise ValueError(f"image size must be at least 16x16, got {h}x{w}")
            p = replace(p, camera=replace(p.camera, size=(h, w)))
        return p


def preset_to_dict(p: Preset) -> dict:
    return asdict(p)


_GERMANY = GeoSpec(lat=52.2105, lon=7.0240, crs="EPSG:25832", vertical_crs="EPSG:7837",
                   vertical_datum="DHHN2016", geoid_offset_m=45.3)  # fmt: skip



def _romania(lat: float, lon: float, geoid_offset_m: float, crs: str = "EPSG:32635") -> GeoSpec:
    """A UFO Depth / WildUAV-like site in Romania: UTM, EGM2008 heights."""
    return GeoSpec(lat=lat, lon=lon, crs=crs, vertical_crs="EPSG:3855", vertical_datum="EGM2008",
                   geoid_offset_m=geoid_offset_m)  # fmt: skip


PRESETS: dict[str, Preset] = {}


def _add(**fields) -> None:
    p = Preset(**fields)
    PRESETS[p.name] = p


_add(
    name="flat-urban",
    description="UAVid Germany-like: flat suburb, gabled houses and blocks, 45 deg pitch, 40-50 m AGL",
    geo=_GERMANY,
    terrain=TerrainSpec(base_height_m=41.0, hill_amplitude_m=1.2, hill_wavelength_m=600.0, roughness_m=0.2, grid_m=4.0),
    areas=(
        AreaSpec("a", layout="grid", half_size_m=330.0, settlement_m=250.0),
        AreaSpec("b", offset_m=(1450.0, 700.0), layout="grid", half_size_m=280.0,
                 settlement_m=200.0, block_m=95.0, large_building_prob=0.2),  # fmt: skip
    ),
    sequences=(
        SequenceSpec("seq1", "a", "forward", agl_m=45.0, offset_m=(0.0, -20.0)),
        SequenceSpec("seq2", "a", "orbit", agl_m=48.0, offset_m=(10.0, 15.0)),
        SequenceSpec("seq3", "b", "forward", agl_m=42.0),
    ),
    lidar=LidarSpec(formats=("laz",)),
)

_add(
    name="hilly-mixed",
    description="UFO Depth Oveselu-like: hills with 10-20 deg slopes, village, fields, forest",
    geo=_romania(lat=45.0821, lon=24.0433, geoid_offset_m=38.4),
    terrain=TerrainSpec(base_height_m=310.0, hill_amplitude_m=11.5, hill_wavelength_m=420.0, roughness_m=0.4, grid_m=3.0),
    areas=(
        AreaSpec("a", layout="village", half_size_m=380.0, settlement_m=170.0, block_m=60.0,
                 house_prob=0.7, large_building_prob=0.03, garden_trees_per_ha=14.0,
                 forest_patches=4, forest_radius_m=75.0, conifer_frac=0.15),  # fmt: skip
        AreaSpec("b", offset_m=(-1300.0, 900.0), layout="village", half_size_m=300.0,
                 settlement_m=120.0, block_m=60.0, house_prob=0.6, forest_patches=3),  # fmt: skip
    ),
    sequences=(
        SequenceSpec("seq1", "a", "forward", agl_m=50.0, offset_m=(0.0, -30.0)),
        SequenceSpec("seq2", "a", "orbit", agl_m=52.0, offset_m=(30.0, 20.0)),
        SequenceSpec("seq3", "b", "forward", agl_m=50.0),
    ),
    gdem=GdemSpec(noise_m=1.8),
)

_add(
    name="flat-shallow",
    description="UFO Depth Chilia-like: flat delta village and fields at a shallow pitch, depths 50-250 m",
    geo=_romania(lat=45.4190, lon=29.2770, geoid_offset_m=29.6),
    terrain=TerrainSpec(base_height_m=3.0, hill_amplitude_m=0.6, hill_wavelength_m=800.0, roughness_m=0.15, grid_m=5.0),
    areas=(
        AreaSpec("a", layout="rural", half_size_m=520.0, settlement_m=230.0, block_m=70.0,
                 house_prob=0.75, large_building_prob=0.04, garden_trees_per_ha=12.0,
                 forest_patches=2, forest_radius_m=70.0, conifer_frac=0.05),  # fmt: skip
        AreaSpec("b", offset_m=(1700.0, -900.0), layout="rural", half_size_m=450.0,
                 settlement_m=160.0, forest_patches=1),  # fmt: skip
    ),
    sequences=(
        SequenceSpec("seq1", "a", "forward", agl_m=62.0, pitch_deg=30.0, speed_mps=6.0,
                     offset_m=(0.0, -150.0)),  # fmt: skip
        SequenceSpec("seq2", "a", "forward", agl_m=60.0, pitch_deg=31.0, speed_mps=6.0,
                     heading_deg=None, offset_m=(-60.0, -130.0), curve_deg=25.0),  # fmt: skip
        SequenceSpec("seq3", "b", "forward", agl_m=62.0, pitch_deg=30.0, speed_mps=6.0,
                     offset_m=(0.0, -120.0)),  # fmt: skip
    ),
    depth_range=(50.0, 250.0),
)

_add(
    name="hilly-lake",
    description="WildUAV-like: low flight over hills, a lake, forest and meadows, few buildings",
    geo=_romania(lat=46.7712, lon=23.5897, geoid_offset_m=40.9, crs="EPSG:32634"),
    terrain=TerrainSpec(base_height_m=420.0, hill_amplitude_m=10.5, hill_wavelength_m=380.0, roughness_m=0.45, grid_m=3.0),
    areas=(
        AreaSpec("a", layout="wild", half_size_m=360.0, settlement_m=120.0, block_m=70.0,
                 house_prob=0.35, large_building_prob=0.0, garden_trees_per_ha=10.0,
                 forest_patches=5, forest_radius_m=80.0, conifer_frac=0.4,
                 field_trees_per_ha=7.0, parked_car_prob=0.05, lake=True, lake_radius_m=100.0,
                 default_cover="meadow"),  # fmt: skip
        AreaSpec("b", offset_m=(1100.0, 1100.0), layout="wild", half_size_m=300.0,
                 settlement_m=80.0, house_prob=0.3, forest_patches=4, conifer_frac=0.5,
                 field_trees_per_ha=7.0, default_cover="meadow"),  # fmt: skip
    ),
    sequences=(
        # toward the lake, from its southern shore
        SequenceSpec("seq1", "a", "forward", agl_m=32.0, pitch_deg=38.0, speed_mps=4.0,
                     heading_deg=0.0, offset_m=(0.0, -185.0)),  # fmt: skip
        SequenceSpec("seq2", "a", "orbit", agl_m=35.0, pitch_deg=40.0, offset_m=(0.0, -118.0)),
        SequenceSpec("seq3", "b", "forward", agl_m=33.0, pitch_deg=38.0, speed_mps=4.0),
    ),
    gdem=GdemSpec(noise_m=2.0),
)

_add(
    name="tiny",
    description="small flat-urban world for unit tests (96x192 px, 4 frames per sequence)",
    geo=_GERMANY,
    terrain=TerrainSpec(base_height_m=41.0, hill_amplitude_m=1.0, hill_wavelength_m=400.0, roughness_m=0.2, grid_m=4.0),
    areas=(
        AreaSpec("a", layout="grid", half_size_m=150.0, settlement_m=120.0, block_m=70.0,
                 forest_patches=0),  # fmt: skip
        AreaSpec("b", offset_m=(520.0, 160.0), layout="grid", half_size_m=120.0,
                 settlement_m=90.0, forest_patches=0),  # fmt: skip
    ),
    sequences=(
        SequenceSpec("seq1", "a", "forward", frames=4, offset_m=(0.0, -20.0)),
        SequenceSpec("seq2", "a", "orbit", frames=4, agl_m=48.0),
        SequenceSpec("seq3", "b", "forward", frames=4),
    ),
    camera=CameraSpec(size=(96, 192)),
    lidar=LidarSpec(density_per_m2=1.5, tile_size_m=200.0, formats=("las", "laz")),
    gdem=GdemSpec(margin_m=60.0),
    gcp=GcpSpec(per_area=5, min_views=2),
)


def get_preset(name: str) -> Preset:
    from ..errors import InputError

    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(
            f"unknown synth preset {name!r}; choose one of {sorted(PRESETS)}"
        ) from None

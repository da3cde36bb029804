"""The synthetic world: UAVid-like scenes with exact ground truth, written in the formats real
data has (units, frames and datums in ``docs/conventions.md``).

    from uavid3d.synth import generate, PRESETS, build_world
    generate("flat-urban", "out/", seed=0)          # CLI: uavid3d synth flat-urban --out out/
    world = build_world(PRESETS["tiny"], seed=0)    # ground truth: world.surface_height(x, y)

``generate(preset, out, *, seed=0, frames=None, size=None, preview=False, distortion=None,
video=False)``: ``frames`` per sequence and ``size`` (H, W) default to the preset's (512x1024
for the paper presets, 96x192 for ``tiny``); ``distortion=True`` renders the raw frames through
a wide-angle lens (OpenCV k1, k2, p1, p2 in world.json) while gt/ stays pinhole.

Output folder (``generate`` returns it)::

    world.json                      truth and every parameter: preset, seed, CRS, vertical datum,
                                    global shift, geoid offset, camera, sequences (home point,
                                    height), GCPs, epoch changes (objects that differ between the
                                    LiDAR and the video: id, kind, change, epochs, bbox in world
                                    coordinates), GDEM model, LiDAR and prediction parameters
    sequences/<seq>/Images/000000.png ...   raw video frames (8-bit RGB; distorted when the
                                    camera has lens distortion), UAVid-style
    sequences/<seq>/Labels/000000.png ...   UAVid colour labels (8 classes) of the same frames
    sequences/<seq>/<seq>.mp4       with ``video=True``: the frames as MPEG-4 video at the fps
    lidar/als_<E>_<N>.laz|las       ALS tiles of the older epoch (LAZ for the paper presets, LAS
                                    and LAZ alternating for tiny): LAS 1.4 point format 6, WKT CRS
                                    VLR (compound projected + orthometric height, e.g.
                                    EPSG:25832+7837), unshifted coordinates, ASPRS classes
                                    2 ground, 5 vegetation, 6 building, 9 water, 1 other
                                    (vehicles); tiles named by their lower-left corner (metres)
    gdem/TDM1_EDEM_10_N..E..._EDEM_W84.tif   TanDEM-X-like 30 m EDEM crop: EPSG:4326, 1"
                                    latitude spacing, longitude spacing by latitude band, float32,
                                    nodata -32767, AREA_OR_POINT=Point, heights WGS84 ellipsoidal
                                    (= orthometric + world.json geoid_offset_m), a surface model
    gcp_list.txt                    OpenDroneMap: CRS line, then "geo_x geo_y geo_z im_x im_y
                                    image_name gcp_name" (projected CRS unshifted, orthometric
                                    heights, pixel coordinates with pixel centres at +0.5, image
                                    names relative to sequences/, e.g. seq1/Images/000003.png)
    flightlog/<seq>.csv             time_s,image,lat,lon,abs_alt_m,rel_alt_m - GPS-like (noise,
                                    random-walk bias), abs_alt WGS84 ellipsoidal with a bias,
                                    rel_alt barometric above take-off; the first row is the
                                    take-off point on the ground straight below frame 0
                                    (rel_alt 0, no image): the altitude-sync reference
    gt/dataset.json, gt/<preset>-<area>/...  exact GT in the canonical store layout
                                    (uavid3d.store): one scene per area (e.g. flat-urban-a holds
                                    seq1 and seq2, flat-urban-b holds seq3); pinhole, z-depth
                                    uint16 PNG (depth_scale 64), 0 = sky; semantic/ class-index
                                    labels of every frame (the pinhole render's); frames.csv poses are
                                    cam_from_world in the world frame, agl_m exact; scene.json
                                    has depth_range and ``sources`` (paths relative to the scene
                                    folder: sequences, lidar files + CRS + datum, gdem file +
                                    datum, geoid offset, gcp_list, flight logs, predictions)
    predictions/<model>/<frame_id>.npy   float32 relative disparity of a simulated model
                                    (``da-like``: SSI-normalised, paper Eq. 1-2, GT size;
                                    ``ssl-like``: up to a drifting scale, half size)
    predictions/<model>/model.json  the model card: kind, normalisation, error model
    preview.png                     with ``preview=True``

Frame ids are ``<sequence>_<index:06d>``; image ``<index:06d>.png`` of a sequence is frame
``index``, taken at ``index / fps`` seconds. Same preset, seed, frames and size give the same
bytes.

Modules, in the order of the data flow: :mod:`.presets` (the parameters), :mod:`.world` (the
:class:`World` and its ground truth accessors; :func:`build_world` composes :mod:`.terrain`
(height field, DTM grid, lakes), :mod:`.roads`, :mod:`.areas` (occupancy and cover rasters),
:mod:`.populate` with :mod:`.buildings`, :mod:`.vegetation` and :mod:`.vehicles`, which add to
an :mod:`.assembly` of :mod:`.meshes`), :mod:`.flight` (plans and camera poses),
:mod:`.textures` + :mod:`.render` (frames, depth, labels), :mod:`.sensors` (LiDAR, GDEM, GCPs,
flight logs), :mod:`.predictions`, :mod:`.generate` (the output folder) and :mod:`.preview`.
The command is ``uavid3d.cli.synth``.
"""

from .generate import generate, scene_id_of
from .predictions import MODELS
from .presets import PRESETS, Preset, get_preset
from .world import World, build_world

__all__ = [
    "generate",
    "PRESETS",
    "Preset",
    "get_preset",
    "MODELS",
    "World",
    "build_world",
    "scene_id_of",
]

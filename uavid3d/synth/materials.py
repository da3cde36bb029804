"""Material ids of the synthetic world and their mapping to UAVid semantic classes and ASPRS
LiDAR classes.

Mesh materials (< 20) are stored per triangle; the terrain's ground cover (>= 20) is resolved
per pixel from roads, the cover rasters and the field parcels (:mod:`uavid3d.synth.world`).
"""

from __future__ import annotations

import numpy as np

# mesh materials
SKY, TERRAIN, WATER, WALL, ROOF_TILES, ROOF_FLAT, CHIMNEY = 0, 1, 2, 3, 4, 5, 6
CANOPY, CONIFER, TRUNK, BUSH, CAR_BODY, CAR_GLASS, SHED, HVAC, SOLAR = (
    7,
    8,
    9,
    10,
    11,
    12,
    13,
    14,
    15,
)
# ground cover (resolved per pixel on TERRAIN)
ASPHALT, SIDEWALK, LAWN, FIELD, SOIL, PAVEMENT, PARKING = 20, 21, 22, 23, 24, 25, 26
FOREST_FLOOR, MEADOW, GRAVEL, SAND, GCP_TARGET, TRACK = 27, 28, 29, 30, 31, 32
# cover raster codes (uint8): 0 = area default (fields / meadow), else one of the ids above
N_MATERIALS = 40

NAMES = {SKY: "sky", TERRAIN: "terrain", WATER: "water", WALL: "wall", ROOF_TILES: "roof_tiles",
         ROOF_FLAT: "roof_flat", CHIMNEY: "chimney", CANOPY: "canopy", CONIFER: "conifer",
         TRUNK: "trunk", BUSH: "bush", CAR_BODY: "car_body", CAR_GLASS: "car_glass",
         SHED: "shed", HVAC: "hvac", SOLAR: "solar", ASPHALT: "asphalt", SIDEWALK: "sidewalk",
         LAWN: "lawn", FIELD: "field", SOIL: "soil", PAVEMENT: "pavement", PARKING: "parking",
         FOREST_FLOOR: "forest_floor", MEADOW: "meadow", GRAVEL: "gravel", SAND: "sand",
         GCP_TARGET: "gcp_target", TRACK: "track"}  # fmt: skip

VEGETATION = (CANOPY, CONIFER, TRUNK, BUSH)
BUILDING = (WALL, ROOF_TILES, ROOF_FLAT, CHIMNEY, SHED, HVAC, SOLAR)
VEHICLE = (CAR_BODY, CAR_GLASS)

# UAVid's 8 classes and their label colours (RGB), in the dataset's order.
UAVID_CLASSES = ("clutter", "building", "road", "tree", "low_vegetation", "moving_car",
                 "static_car", "human")  # fmt: skip
UAVID_COLORS = np.array([[0, 0, 0], [128, 0, 0], [128, 64, 128], [0, 128, 0], [128, 128, 0],
                         [64, 0, 128], [192, 0, 192], [64, 64, 0]], np.uint8)  # fmt: skip

UAVID_OF = np.zeros(N_MATERIALS, np.uint8)  # default: clutter
UAVID_OF[list(BUILDING)] = 1
UAVID_OF[[ASPHALT, PARKING, TRACK]] = 2
UAVID_OF[[CANOPY, CONIFER, TRUNK]] = 3
UAVID_OF[[BUSH, LAWN, FIELD, FOREST_FLOOR, MEADOW]] = 4
UAVID_OF[list(VEHICLE)] = 6

# ASPRS LAS classes: 1 unclassified, 2 ground, 5 high vegetation, 6 building, 9 water.
ASPRS_OF = np.full(N_MATERIALS, 1, np.uint8)
ASPRS_OF[[TERRAIN] + list(range(20, 33))] = 2
ASPRS_OF[list(VEGETATION)] = 5
ASPRS_OF[list(BUILDING)] = 6
ASPRS_OF[WATER] = 9

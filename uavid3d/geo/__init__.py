"""Geodata readers and GDEM preparation, shared by the builder and TanDepth's pre-flight set-up.

One module per job: :mod:`.crs` (CRS parsing, the one CRS comparison, the world frame),
:mod:`.datums` (vertical datums, geoid offsets, the datum check), :mod:`.raster` (affine and
bilinear helpers), :mod:`.dem` (DEM GeoTIFF reading, the DEM surface in the world frame),
:mod:`.densify`, :mod:`.tiles` (the tile store), :mod:`.lidar` (the one LAS/LAZ reader),
:mod:`.flightlog` (the one flight-record reader), :mod:`.gcp` (GCP files), :mod:`.altitude`
(altitude sync, AGL) and :mod:`.prepare` (DEM GeoTIFF -> tile store for a scene).

Conventions: world = projected CRS minus ``global_shift``, z up, metres; every artefact records
CRS, shift and vertical datum.
"""

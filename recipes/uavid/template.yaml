# Template recipe for one scene of the real UAVid data (UAVid-3D-Scenes, paper section
# "The UAVid-3D-Scenes Dataset"). Copy it, or let `uavid3d recipes propose` copy its settings:
#
#   uavid3d recipes propose UAVID_ROOT --template recipes/uavid/template.yaml --out recipes/uavid/scenes
#
# then check and build each proposed scene:
#
#   uavid3d recipes check recipes/uavid/scenes/*.yaml
#   uavid3d build recipes/uavid/scenes/scene01.yaml --inputs UAVID_ROOT --workdir work
#
# Nothing below names real sequences: the grouping into scenes and the Germany/China split come
# from `recipes propose` (visual overlap) or from you, never from a list invented here.
format: 1
scene: uavid-scene                 # replaced by the proposal (scene01, scene02, ...)
inputs: .                          # pass --inputs UAVID_ROOT (the folder holding train/ valid/ test/)
description: "UAVid scene (Germany): oblique 4K video, LiDAR georeferencing"
location:
  crs: "EPSG:25832"                # ETRS89 / UTM zone 32N, the German state LiDAR's CRS
  global_shift: auto               # rounded LiDAR centre; or [E, N, 0]
  vertical_datum: DHHN2016         # orthometric heights of the LiDAR
sequences:                         # filled in by the proposal; one entry per sequence, e.g.
  - {name: seqN, images: train/seqN/Images}
  #  - {name: seqM, video: videos/seqM.mp4, sample_fps: 5, kind: dense}   # full videos (4K)
frames:
  size: [512, 1024]                # H x W of the published frames, as in the paper
  source_fps: 30.0                 # frame rate of the videos (check your copy); Images/ folders hold
                                   # every 100th frame, numbered by video frame
  sample_fps: 2.0                  # the paper: 2 fps (and 5 fps for some dense German frames); on
                                   # the clock: the frame nearest each tick, so Images/ keeps all 10
  kind: dense                      # German scenes: dense labels (dense stage); China: sparse
# No `camera:` section: UAVid publishes no calibration, so SfM estimates a SIMPLE_RADIAL camera
# and the sfm stage undistorts the frames (pycolmap) and rescales K to 512x1024.
sfm:
  preset: oblique                  # affine SIFT, sequential matching + local vocabulary tree
  # The incremental mapper (this preset's), not oblique-global: on the build cost curve
  # (`uavid3d perf --build`, flat-urban-a at 384x768, README) its SfM took 0.62-0.64x the
  # global mapper's CPU time at 24, 48 and 96 frames a scene, with every frame registered and
  # the same camera error after georeferencing (median 0.05-0.07 m); at 384 frames (a 480 m
  # forward pass) it cost about the same (1204 vs 1081 CPU s) and bent that pass far less
  # (0.88 m max against the truth, the global mapper 13.5 m), and a UAVid scene is hundreds
  # of frames.
  camera_mode: per_sequence        # zoom and focus may differ between flights
  # pose_priors: auto (default): with a georef.flightlog below, its GPS positions hold the
  # mapping (3 m sigma; docs/conventions.md, "Geometry QA"); none: map without them.
  # matcher: exact (default): SIFT matches the same on every run, so a rebuild or a resumed
  # build is byte-identical; colmap: pycolmap's faiss matcher, approximate and not repeatable
  # on images of 512+ features (docs/conventions.md, "Reproducible bytes").
georef:
  preset: gcp-icp
  # The paper picked point correspondences by hand; write them as an OpenDroneMap GCP file
  # (CRS line, then geo_x geo_y geo_z im_x im_y image_name gcp_name; image names relative to
  # the inputs folder, e.g. train/seqN/Images/000300.png).
  gcp: {file: gcp/scene_gcp_list.txt, vertical_datum: DHHN2016}
  # Or a flight log per sequence (GPS: WGS84 ellipsoidal; give the geoid undulation, ~47 m in
  # NRW, as a negative height offset - no geoid grid is guessed):
  # flightlog: {files: "flightlog/{sequence}.csv", crs: "EPSG:4326", vertical_datum: ellipsoidal, height_offset_m: -47.0}
  lidar:
    files: ["lidar/*.laz"]         # state open data tiles (several per scene; cropped on read)
    crs: "EPSG:25832"              # checked against the tiles' CRS VLR
    vertical_datum: DHHN2016
    classes: [2, 6]                # ground and roofs: stable over the ~4 years to the video
sparse: {min_track_length: 3, max_reproj_error: 1.5}
# Multi-view stereo for the frames of kind dense: auto = COLMAP PatchMatch where pycolmap has
# CUDA (the cuda extra), else the CPU plane sweep; none = sparse labels only.
dense: {preset: auto}
masks: null                        # e.g. "masks/{sequence}" for horizon masks (0 = masked)
depth_range: [30.0, 150.0]
gdem: {files: ["gdem/*.tif"], vertical_datum: ellipsoidal}    # TanDEM-X 30 m EDEM tiles

# Recipe for the synthetic preset 'hilly-lake': WildUAV-like low flight over hills and a lake (uavid3d synth hilly-lake).
#
#   uavid3d synth hilly-lake --out data/synth/hilly-lake
#   uavid3d build recipes/synthetic/hilly-lake.yaml --inputs data/synth/hilly-lake --workdir work
#
# Two scenes, one per flight area of the preset (area a: seq1 + seq2, area b: seq3), like
# the paper's scenes made of the sequences recorded over one place. The build reads only the
# raw inputs (sequences/, lidar/, gcp_list.txt, flightlog/, gdem/), never gt/.
format: 1
inputs: ../../data/synth/hilly-lake
description: "WildUAV-like low flight over hills and a lake (uavid3d synth hilly-lake)"
location:
  crs: "EPSG:32634"
  global_shift: auto
  vertical_datum: EGM2008
frames: {size: [512, 1024], source_fps: 2.0, kind: dense}
# The synthetic camera is a calibrated pinhole with a 72 deg horizontal field of view:
# fx = fy = 512 / tan(36 deg) at 512x1024; rescaled when the frames are rendered smaller.
camera: {model: PINHOLE, params: [704.7075432812409, 704.7075432812409, 512.0, 256.0], size: [512, 1024]}
# Global SfM (GLOMAP): the incremental mapper started from a planar pair on a straight forward
# pass and bent the model by metres; 4096 affine SIFT features per 512x1024 frame keep the
# matching to minutes on two cores.
sfm: {preset: oblique-global, max_num_features: 4096, retrieval_images: 10}
georef:
  preset: gcp-icp
  gcp: {file: gcp_list.txt, vertical_datum: EGM2008}
  # GPS heights are WGS84 ellipsoidal: orthometric = ellipsoidal - geoid undulation (40.9 m here).
  flightlog: {files: "flightlog/{sequence}.csv", crs: "EPSG:4326", vertical_datum: ellipsoidal, height_offset_m: -40.9}
  # The LiDAR is older than the video: align on ground (2) and buildings (6) only.
  lidar: {files: ["lidar/*.laz", "lidar/*.las"], vertical_datum: EGM2008, classes: [2, 6]}
sparse: {min_track_length: 3, max_reproj_error: 1.5}
depth_range: [30.0, 150.0]
gdem: {files: ["gdem/*.tif"], vertical_datum: ellipsoidal, vertical_offset_m: -40.9}
scenes:
  - scene: hilly-lake-a
    sequences:
      - {name: seq1, images: sequences/seq1/Images}
      - {name: seq2, images: sequences/seq2/Images}
  - scene: hilly-lake-b
    sequences:
      - {name: seq3, images: sequences/seq3/Images}

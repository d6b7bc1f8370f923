# Example session.yaml for `tensorhand process session.yaml --out results/`.
# Paths are relative to this file. Validated on load: unknown or missing keys are errors naming the key.
fps: 30                         # every video must have this frame rate
reference_camera: cam2          # its camera coordinate system is the reference (RCS)
layout: right_hand              # bundled layout (configs/layouts/) or a path to your own YAML
dictionary: DICT_4X4_50         # ArUco dictionary of the hand markers
marker_size_mm: 9.0             # nominal printed marker side s0 (black square)

board:                          # the ChArUco board filmed before the session (tensorhand print-board)
  squares_x: 8
  squares_y: 10
  square_mm: 12.0
  marker_mm: 9.0
  dictionary: DICT_4X4_50
  legacy: false                 # true for boards generated with OpenCV < 4.6 (even number of rows)
  spacing_mm: 24.0              # caliper: centre-to-centre of horizontally adjacent markers

sync: audio                     # audio (clap at the start of each recording) | none | {offsets: {...}}
# sync:
#   offsets:                    # session frame k = camera frame k + offset; one mapping for both videos, or:
#     hand: {cam0: 12, cam1: 0, cam2: 0, cam3: -4, cam4: 7}
#     board: {cam0: 3, cam1: 0, cam2: 0, cam3: 1, cam4: 9}
sync_min_confidence: 2.0        # correlation peak ratio below which an audio offset is refused
                                # (the default; experiments/results/sync_confidence.md)

checkerboard:                   # for cameras that calibrate from a checkerboard video
  inner: [12, 9]                # inner corners (columns, rows): the paper's board
  square_mm: 20.0

cameras:
  cam0:
    hand_video: videos/GX010001.MP4
    board_video: videos/GX010011.MP4
    checkerboard_video: videos/GX010021.MP4   # calibrated once, cached in <out>/intrinsics/cam0.yaml
  cam1:
    hand_video: videos/GX010002.MP4
    board_video: videos/GX010012.MP4
    intrinsics: calib/cam1.yaml               # OpenCV YAML (tensorhand calibrate-intrinsics)
  cam2:
    hand_video: videos/GX010003.MP4
    board_video: videos/GX010013.MP4
    intrinsics: calib/cam2.yaml
  cam3:
    hand_video: videos/GX010004.MP4
    board_video: videos/GX010014.MP4
    intrinsics: calib/cam3.yaml
  cam4:
    hand_video: videos/GX010005.MP4
    board_video: videos/GX010015.MP4
    intrinsics: calib/cam4.yaml

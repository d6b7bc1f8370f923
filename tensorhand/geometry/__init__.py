"""Pure geometry, one copy of each formula: :mod:`~tensorhand.geometry.camera` (OpenCV camera model over batched
tensors), :mod:`~tensorhand.geometry.rotations` (YZX decomposition, nearest rotation, weighted Kabsch),
:mod:`~tensorhand.geometry.square` (a marker's corners, the square-to-quad homography) and
:mod:`~tensorhand.geometry.camera_graph` (which cameras reach the reference, and by which path)."""

"""The application pipeline: detections and videos → rig and joint angles.

Layer between the command line and the stages: ``cli → pipeline → {maths,
video, ba} → io``. Modules:

- :mod:`~tensorhand.pipeline.process` — ``tensorhand process``: videos → angles in one run;
- :mod:`~tensorhand.pipeline.frontend` — its video front end (checks, intrinsics, sync, detection);
- :mod:`~tensorhand.pipeline.options` — :class:`~tensorhand.pipeline.options.ProcessOptions`;
- :mod:`~tensorhand.pipeline.calibration` — the board stage: size factors and extrinsics of a rig;
- :mod:`~tensorhand.pipeline.board_refine` — the board bundle adjustment kept only where it is better.

Nothing is imported here, so importing one module does not load the others.
"""

"""tensorhand: finger-joint rotation angles from multi-camera ArUco video.

Stages of SPEC §4, one module each:

==========================  ==========================================
§4.1 synchronise (audio)    ``tensorhand.video.sync``
§4.2 detect / planar pose   ``tensorhand.pose`` (batched IPPE)
§4.3 marker size            ``tensorhand.intercalib.marker_size_factors``
§4.4 intercalibration       ``tensorhand.intercalib.intercalibrate``
§4.5 solution selection     ``tensorhand.selection``
§4.6 joint angles           ``tensorhand.angles``
§7   bundle adjustment      ``tensorhand.ba``
==========================  ==========================================

``tensorhand.engine`` strings the pure stages together over a whole session;
``tensorhand.io`` reads and writes the interchange files; ``tensorhand.synth``
simulates sessions with known ground truth; ``tensorhand.testing.reference`` is a plain
per-entry NumPy implementation used by tests and benchmarks.
"""

__version__ = "0.1.0"

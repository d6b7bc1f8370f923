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
simulates sessions with known ground truth; ``tensorhand.reference`` is a plain
per-entry NumPy implementation used by tests and benchmarks.
"""

import os as _os

# Large CPU tensors (a session's pose tables are hundreds of MB) in transparent huge pages: faulting them in is
# ~1.5x faster. Read by torch's CPU allocator on its first large allocation (so only effective when tensorhand
# is imported before torch allocates); set THP_MEM_ALLOC_ENABLE=0 to opt out. Linux only, a no-op elsewhere.
_os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

__version__ = "0.1.0"

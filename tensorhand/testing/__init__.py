"""Checking the engine against known truth: the reference loop, the evaluation, the demo.

- :mod:`tensorhand.testing.reference` — a plain per-entry NumPy/OpenCV loop written
  from SPEC.md, deliberately independent of the engine's code (its own copies of
  the formulas), which the batched engine must match.
- :mod:`tensorhand.testing.evaluate` — angle errors, oracle choices and RMSE
  tables against the simulator's truth (:mod:`tensorhand.synth`).
- :mod:`tensorhand.testing.demo` — ``tensorhand demo`` and
  ``experiments/accuracy.py``: simulate, intercalibrate, run the engine, compare.
- :mod:`tensorhand.testing.evaluate_video` — the rendered-video evaluation of a
  ``tensorhand process`` output against the renderer's truth.

Nothing here is imported by the pipeline; the submodules are imported on demand
(``demo`` and ``evaluate`` import the engine and torch).
"""

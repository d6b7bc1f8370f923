"""BA tests: compile fast. XLA's CPU backend spends most of these tests compiling the
solver; its LLVM optimisation level barely matters for these tiny problems, so lower it
(read when the backend first starts, i.e. before any JAX computation of the session)."""

import os

if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

"""Many sessions at once: ``tensorhand batch`` (study files, backends, resumable runs, study outputs)."""

from __future__ import annotations

from .backends import Backend, LocalBackend, make_backend

__all__ = ["Backend", "LocalBackend", "make_backend"]

"""Many sessions at once: ``tensorhand batch`` (study files, backends, resumable runs, study outputs).

>>> from tensorhand.batch import load_study_file, run_study, load_study   # doctest: +SKIP
>>> result = run_study(load_study_file("study.yaml"), "out")              # doctest: +SKIP
>>> angles = load_study("out")  # every session's angles, a `session` column  # doctest: +SKIP
"""

from __future__ import annotations

from .backends import Backend, LocalBackend, make_backend
from .run import SessionOutcome, StudyResult, run_study
from .store import load_study
from .study import Study, StudySession, load_study_file, study_from_paths

__all__ = ["Backend", "LocalBackend", "make_backend", "Study", "StudySession", "load_study_file",
           "study_from_paths", "run_study", "StudyResult", "SessionOutcome", "load_study"]

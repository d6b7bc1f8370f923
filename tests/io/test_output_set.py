"""Output sets written as a unit, crash recovery, and the output-folder lock (tensorhand.io.outputs)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tensorhand.errors import InputError
from tensorhand.io import outputs
from tensorhand.io.outputs import JOURNAL, LOCK, PREVIOUS, STAGING, OutputLock, output_dir, recover

MANAGES = ("a.txt", "b.txt", "c.txt", "plots")


def _tree(out: Path, hidden: bool = True) -> dict[str, str]:
    """Every file's text (``hidden=False``: what a user listing the folder sees, not the dot entries)."""
    return {str(p.relative_to(out)): p.read_text() for p in sorted(out.rglob("*"))
            if p.is_file() and (hidden or not p.relative_to(out).parts[0].startswith("."))}


def _old_set(out: Path) -> dict[str, str]:
    out.mkdir(parents=True, exist_ok=True)
    (out / "a.txt").write_text("old a")
    (out / "b.txt").write_text("old b")
    (out / "plots").mkdir(exist_ok=True)
    (out / "plots" / "p.png").write_text("old plot")
    (out / "notes.txt").write_text("the user's")       # not in the set: never touched
    (out / "work").mkdir(exist_ok=True)
    (out / "work" / "chunk_0.npz").write_text("cache")  # the resumable work folder: never touched
    return _tree(out)


def _write_new(oset) -> None:
    oset.path("a.txt").write_text("new a")
    oset.path("c.txt").write_text("new c")
    oset.path("plots").mkdir()
    (oset.path("plots") / "q.png").write_text("new plot")


def _expected_new(old: dict[str, str]) -> dict[str, str]:
    keep = {k: v for k, v in old.items() if k in ("notes.txt", "work/chunk_0.npz")}
    return {**keep, "a.txt": "new a", "c.txt": "new c", "plots/q.png": "new plot"}


def test_commit_replaces_the_whole_set_and_nothing_else(tmp_path):
    out = tmp_path / "out"
    old = _old_set(out)
    with output_dir(out, "test", MANAGES) as oset:
        _write_new(oset)
        assert _tree(out, hidden=False) == old  # staged, not yet visible
        paths = oset.commit()
    assert _tree(out) == _expected_new(old)  # b.txt of the old set is gone with it: no mixed set
    assert sorted(p.name for p in paths) == ["a.txt", "c.txt", "plots"]
    with pytest.raises(ValueError):
        oset.path("elsewhere.txt")


def test_a_failed_run_leaves_the_old_set(tmp_path):
    out = tmp_path / "out"
    old = _old_set(out)
    with pytest.raises(OSError):
        with output_dir(out, "test", MANAGES) as oset:
            oset.path("a.txt").write_text("new a")
            raise OSError(28, "No space left on device")
    assert _tree(out) == old and not (out / STAGING).exists() and not (out / LOCK).exists()


def test_a_crash_at_any_rename_is_completed_by_the_next_run(tmp_path, monkeypatch):
    """Kill the commit after each possible number of renames: the next run finishes it (the new set),
    and a crash before the journal leaves the old set."""
    real = os.replace
    n_renames = None
    k = 0
    while n_renames is None or k <= n_renames:
        out = tmp_path / f"out{k}"
        old = _old_set(out)
        calls = []

        def dying_replace(src, dst, _k=k):
            if len(calls) == _k:
                raise KeyboardInterrupt("killed")  # not an OSError: nothing may clean up after it
            calls.append((src, dst))
            real(src, dst)

        monkeypatch.setattr(outputs.os, "replace", dying_replace)
        try:
            with output_dir(out, "test", MANAGES) as oset:
                _write_new(oset)
                oset.commit()
            n_renames = len(calls)  # no crash: every rename was done
        except KeyboardInterrupt:
            pass
        monkeypatch.setattr(outputs.os, "replace", real)
        crashed_after_journal = (out / JOURNAL).exists()  # the first rename is the journal's own (atomic) write
        note = recover(out)
        assert _tree(out) == (_expected_new(old) if crashed_after_journal or n_renames == len(calls) else old), k
        assert not any((out / n).exists() for n in (STAGING, PREVIOUS, JOURNAL)), k
        assert (note is not None) == crashed_after_journal, (k, note)
        k += 1
    assert n_renames >= 6  # journal + 3 old entries out + 3 new entries in


def test_lock_refuses_a_second_run_and_names_it(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    first = OutputLock(out, "tensorhand process s.yaml")
    first.acquire()
    try:
        with pytest.raises(InputError, match=rf"another tensorhand run .*pid {os.getpid()} on host "
                                             rf"'{socket.gethostname()}', started .*: tensorhand process s\.yaml"):
            with output_dir(out, "test", MANAGES):
                pass
    finally:
        first.release()
    assert not (out / LOCK).exists()
    with output_dir(out, "test", MANAGES) as oset:  # free again
        assert oset.notes == []


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                        "started": "2026-01-01T00:00:00+00:00", "command": "tensorhand angles x"}))
    with output_dir(out, "test", MANAGES) as oset:
        assert any("took over the lock" in n and f"pid {dead.pid}" in n for n in oset.notes), oset.notes
        assert json.loads((out / LOCK).read_text())["pid"] == os.getpid()
    (out / LOCK).write_text(json.dumps({"pid": 1, "host": "elsewhere", "started": "x"}))
    with pytest.raises(InputError, match="another host .*elsewhere.*delete"):
        with output_dir(out, "test", MANAGES):
            pass


def test_unusable_out_is_a_clear_input_error(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="exists and is not a folder"):
        with output_dir(f, "test", MANAGES):
            pass
    with pytest.raises(InputError, match="cannot create the output folder"):
        with output_dir(f / "sub", "test", MANAGES):
            pass


def test_leftovers_of_a_killed_run_are_removed_by_the_next(tmp_path):
    """SIGKILL runs no cleanup: its staging folder (before the journal) is dropped by the next run."""
    out = tmp_path / "out"
    old = _old_set(out)
    (out / STAGING).mkdir()
    (out / STAGING / "a.txt").write_text("half-written")
    with output_dir(out, "test", MANAGES) as oset:
        assert any("removed the unfinished output files" in n for n in oset.notes), oset.notes
        assert not (oset.staging / "a.txt").exists()
    assert _tree(out) == old


def test_read_only_out_is_a_clear_input_error(tmp_path, monkeypatch):
    import errno

    out = tmp_path / "out"
    out.mkdir()
    real = os.open

    def read_only(path, *a, **k):
        if str(path).endswith(LOCK):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(outputs.os, "open", read_only)
    with pytest.raises(InputError, match=r"--out .*out: cannot write into the output folder \(Read-only file system\)"):
        with output_dir(out, "test", MANAGES):
            pass


def test_lock_without_flock(tmp_path):
    """The fallback where fcntl is missing: an exclusive create, the pid decides whether a lock is stale."""
    out = tmp_path / "out"
    out.mkdir()
    a = OutputLock(out, "first")
    a._acquire_excl()
    with pytest.raises(InputError, match=rf"another tensorhand run .*pid {os.getpid()}.*first"):
        OutputLock(out, "second")._acquire_excl()
    a.release()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": "x"}))
    b = OutputLock(out, "third")
    b._acquire_excl()
    assert "took over" in b.note and json.loads((out / LOCK).read_text())["command"] == "third"
    b.release()
    assert not (out / LOCK).exists()

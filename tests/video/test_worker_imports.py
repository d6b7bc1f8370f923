"""The detection workers start without torch and write through the shared atomic writer (tensorhand.io._atomic)."""

import subprocess
import sys
import textwrap

import tensorhand.io._atomic as atomic
import tensorhand.video.jobs as jobs


def test_a_spawned_detection_worker_does_not_import_torch():
    # a pool like detect_cameras' (spawn context, the same initializer), in a fresh interpreter without torch;
    # the worker reports its own sys.modules
    code = textwrap.dedent("""
        import multiprocessing as mp, os
        from concurrent.futures import ProcessPoolExecutor
        from tensorhand.video.jobs import _init_worker
        if __name__ == "__main__":
            ctx = mp.get_context("spawn")
            with ProcessPoolExecutor(1, mp_context=ctx, initializer=_init_worker,
                                     initargs=(ctx.Queue(), os.getpid())) as ex:
                mods = ex.submit(eval, "sorted(__import__('sys').modules)").result(timeout=120)
            print("\\n".join(mods))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=180)
    mods = set(out.stdout.split())
    assert "tensorhand.video.jobs" in mods and "tensorhand.io._atomic" in mods and "cv2" in mods
    assert "torch" not in mods, sorted(m for m in mods if m.startswith("torch"))[:5]


def test_detection_writes_through_the_shared_atomic_writer():
    """The chunk and meta files go through tensorhand.io._atomic (no private copy of the writer in detect)."""
    assert jobs.write_text_atomic is atomic.write_text_atomic and jobs.atomic_path is atomic.atomic_path
    assert not hasattr(jobs, "_atomic_write")

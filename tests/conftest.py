import os
from pathlib import Path

import pytest
import torch

# The bundle-adjustment tests and ``process`` spend most of their JAX time compiling; XLA's CPU backend's LLVM
# optimisation level barely matters for these tiny problems, so lower it for the whole run (read when the
# backend first starts, i.e. before any JAX computation; tests/ba/conftest.py does the same for tests/ba alone).
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache(tmp_path_factory):
    """One JAX compilation cache for the whole test run, in a fresh temporary folder (nothing is kept between
    runs). Tests that build the same bundle-adjustment problem (same shapes and settings) in different modules
    then load its executable instead of compiling it again; ``process`` keeps a cache the user configured
    (tensorhand.pipeline.board_refine.jax_compilation_cache), so it uses this one too. Set before any test, but
    only where JAX is installed and not configured by the user already."""
    try:
        import jax
    except ImportError:
        return
    if jax.config.jax_compilation_cache_dir is None:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))


#: Session fixtures that are expensive to build (renders, ``process`` runs; sim_cli is cheap). Under
#: pytest-xdist (``-n 2`` in pyproject.toml) all modules that use one run on the same worker (XdistGroups).
SHARED_FIXTURES = ("rendered", "processed", "rendered_sessions", "sim_result")


def module_groups(items) -> dict[str, str]:
    """``{module: group}``: each module its own group, where modules that use a fixture of
    ``SHARED_FIXTURES`` (directly or through another fixture) are merged into one group."""
    parent: dict[str, str] = {}

    def find(x: str) -> str:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for item in items:
        mod = item.nodeid.split("::")[0]
        find(mod)
        for name in SHARED_FIXTURES:
            if name in item.fixturenames:
                a, b = find(mod), find("fixture:" + name)
                parent[max(a, b)] = min(a, b)
    return {m: find(m) for m in parent if not m.startswith("fixture:")}


class XdistGroups:
    """pytest-xdist scheduling by :func:`module_groups`: every module's tests run on one worker (its
    module fixtures are built once), and so do all modules sharing an expensive session fixture (each
    worker would build it again). Only the workers know the fixtures: each writes the grouping to a
    file the controller names (``workerinput``) before it reports its collection; the controller's
    scheduler (xdist's LoadScopeScheduling, scope = group) reads it. Replaces the default
    ``--dist load`` only (pytest-xdist 3.8's own ``loadgroup`` marks do not reach the scheduler under
    pytest 9, which ignores the renamed ``item._nodeid``)."""

    def __init__(self) -> None:
        self.folder = None

    def pytest_configure_node(self, node) -> None:
        import tempfile

        if self.folder is None:
            self.folder = tempfile.mkdtemp(prefix="tensorhand-xdist-groups-")
        node.workerinput["tensorhand_groups_folder"] = self.folder

    def pytest_xdist_make_scheduler(self, config, log):
        if config.getvalue("dist") != "load" or self.folder is None:
            return None
        from xdist.scheduler import LoadScopeScheduling

        folder = Path(self.folder)

        class GroupScheduling(LoadScopeScheduling):
            groups: dict[str, str] | None = None

            def _split_scope(self, nodeid: str) -> str:
                import json

                if self.groups is None:
                    self.groups = {}
                    for f in sorted(folder.glob("*.json")):
                        self.groups.update(json.loads(f.read_text()))
                mod = nodeid.split("::")[0]
                return self.groups.get(mod, mod)

        return GroupScheduling(config, log)

    def pytest_unconfigure(self, config) -> None:
        import shutil

        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)


def pytest_configure(config):
    if config.pluginmanager.hasplugin("xdist") and not hasattr(config, "workerinput"):
        config.pluginmanager.register(XdistGroups(), "tensorhand-xdist-groups")


def pytest_collection_modifyitems(config, items):
    folder = getattr(config, "workerinput", {}).get("tensorhand_groups_folder")
    if folder:  # an xdist worker: hand the grouping to the controller (XdistGroups)
        import json

        tmp = Path(folder) / f"{config.workerinput['workerid']}.tmp"
        tmp.write_text(json.dumps(module_groups(items)))
        tmp.replace(tmp.with_suffix(".json"))
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def sim_cli(tmp_path_factory) -> Path:
    """A small simulated session on disk (30 frames, 3 cameras, seed 7, with its board video's detections),
    shared by the command-line tests; tests must not write into it."""
    from tensorhand.synth import SimConfig, simulate_board_session, simulate_session, write_session

    d = tmp_path_factory.mktemp("sim_cli")
    cfg = SimConfig(n_frames=30, n_cameras=3, seed=7)
    write_session(d, simulate_session(cfg), simulate_board_session(cfg, n_frames=60))
    return d



@pytest.fixture(scope="session")
def rendered(tmp_path_factory):
    """A small rendered session shared by the video and report tests (rendered once per test run): 3 cameras,
    960×540, 40 hand + 30 board frames; cam0 calibrates from its checkerboard video. Tests must not write
    into ``info["dir"]``."""
    from tensorhand.synth.rendered import RenderConfig, render_session

    out = tmp_path_factory.mktemp("rendered")
    rc = RenderConfig(n_frames=40, board_frames=30, checker_frames=20, checker_cameras=["cam0"],
                      calibrate_from_video=["cam0"], seed=3)
    info = render_session(out, render=rc)
    info["dir"] = out
    return info


@pytest.fixture(scope="session")
def processed(rendered, tmp_path_factory):
    """``process`` on the shared rendered session as a user would resume it: a run interrupted after one
    detection chunk, then the rerun (default rig: the board bundle adjustment; a Butterworth filter and the
    C3D / MOT / TRC exports). ``(out, report)``; tests read ``out`` or copy from it (``work/`` and
    ``intrinsics/`` are the caches a later run on the same videos resumes from), never write into it."""
    from tensorhand.pipeline.process import ProcessOptions, process_session
    from tensorhand.video.jobs import DetectionInterrupted

    out = tmp_path_factory.mktemp("processed")
    yml = rendered["dir"] / "session.yaml"
    opt = dict(jobs=1, progress=False, chunk_frames=16)
    with pytest.raises(DetectionInterrupted):  # a crash half-way through detection
        process_session(yml, out, ProcessOptions(max_new_chunks=1, **opt))
    assert list((out / "work").rglob("chunk_*.npz")) and not (out / "board_detections.npz").exists()
    # the rerun resumes; with a filter after estimation and the exports (raw angle_deg unchanged by both)
    rep = process_session(yml, out, ProcessOptions(filter="butterworth:6", export=("c3d", "mot", "trc"), **opt))
    return out, rep

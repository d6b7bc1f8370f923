"""Hardware decoding (``--hwaccel``): the CPU's frames where a device exists, a clear error before any work
where none does."""

import numpy as np
import pytest
import torch

from tensorhand.cli import main
from tensorhand.errors import InputError
from tensorhand.video.jobs import detect_cameras
from tensorhand.video.media import DecoderThreading, hwaccel_devices, iter_gray_frames

no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is here: the cuda tests cover it")
has_cuda_type = pytest.mark.skipif("cuda" not in hwaccel_devices(), reason="this PyAV build has no CUDA hwaccel")


def _video(rendered, cam="cam0"):
    return rendered["dir"] / "videos" / f"{cam}_hand.mp4"


def test_an_unknown_device_type_names_what_pyav_offers():
    with pytest.raises(InputError, match="hardware decoder 'no-such-device': this PyAV build offers"):
        DecoderThreading(hwaccel="no-such-device")
    assert DecoderThreading(hwaccel=None).open_options() == {}


@no_gpu
@has_cuda_type
def test_cuda_without_a_device_is_an_input_error_naming_the_file(rendered):
    v = _video(rendered)
    with pytest.raises(InputError, match=r"camera 'cam0' \(.*cam0_hand\.mp4\): cannot open the hardware decoder 'cuda'"):
        next(iter_gray_frames(v, "cam0", threading=DecoderThreading(hwaccel="cuda")))


@no_gpu
@has_cuda_type
def test_process_with_hwaccel_and_no_device_exits_2_before_detection(rendered, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["process", str(rendered["dir"] / "session.yaml"), "--out", str(out), "--hwaccel", "cuda", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "hardware decoder 'cuda'" in err and "_hand.mp4" in err
    assert not (out / "work").exists()  # nothing detected, no partial work left


def test_process_rejects_a_device_type_pyav_lacks(rendered, tmp_path, capsys):
    rc = main(["process", str(rendered["dir"] / "session.yaml"), "--out", str(tmp_path / "o"), "--hwaccel", "bogus",
               "--quiet"])
    assert rc == 2 and "process option hwaccel" in capsys.readouterr().err


@pytest.mark.cuda
def test_cuda_frames_equal_the_cpu_frames(rendered):
    v = _video(rendered)
    cpu = [(i, np.array(f)) for i, f in iter_gray_frames(v)]
    gpu = [(i, np.array(f)) for i, f in iter_gray_frames(v, threading=DecoderThreading(hwaccel="cuda"))]
    assert [i for i, _ in gpu] == [i for i, _ in cpu]
    for (_, a), (_, b) in zip(cpu, gpu):
        np.testing.assert_array_equal(a, b)


@pytest.mark.cuda
def test_cuda_detection_equals_the_cpu_detection(rendered, tmp_path):
    ids = list(range(50))
    cpu = detect_cameras({"cam0": _video(rendered)}, ids, tmp_path / "cpu", jobs=1, show_progress=False)
    gpu = detect_cameras({"cam0": _video(rendered)}, ids, tmp_path / "gpu", jobs=1, show_progress=False,
                         hwaccel="cuda")
    assert np.isfinite(cpu["cam0"][0]).any()
    np.testing.assert_array_equal(cpu["cam0"][0], gpu["cam0"][0])


@no_gpu
@has_cuda_type
def test_a_batch_study_with_hwaccel_gives_its_detection_tasks_the_device(rendered, tmp_path):
    """``tensorhand batch --set hwaccel=cuda``: the plan's detection tasks carry the device and a task
    decodes on it (here: the InputError of a machine without one, from inside the task)."""
    from tensorhand.batch.plan import plan_session
    from tensorhand.batch.run import _detect
    from tensorhand.batch.study import study_from_paths

    ss = study_from_paths([rendered["dir"] / "session.yaml"], defaults={"hwaccel": "cuda"}).sessions[0]
    assert "--hwaccel" in ss.argv
    plan = plan_session(ss, tmp_path / "s")
    assert plan.tasks and all(t.kwargs["hwaccel"] == "cuda" for t in plan.tasks)
    with pytest.raises(InputError, match="hardware decoder 'cuda'"):
        _detect(plan.tasks[0].kwargs)

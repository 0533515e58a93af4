import os
import signal

import cv2
import numpy as np
import pytest

from estimator import InstrumentModel
from servo.app import sim
from servo.app.sim_camera import MAX_IN_FLIGHT, CameraProcess, Capture, LocalCamera
from servo.errors import WorkerError


def _captures(config, n: int) -> list[Capture]:
    models = [InstrumentModel(g) for g in config.instruments]
    rng = np.random.default_rng(5)
    out = []
    for k in range(n):
        true_q = [sim.start_pose(m) + rng.normal(0.0, [0.3, 0.05, 0.05]) for m in models]
        prior = [q + rng.normal(0.0, [0.2, 0.02, 0.02]) for q in true_q]
        targets = [m.tip(q) for m, q in zip(models, true_q, strict=True)]
        # as the loop sends them: plain floats, an instrument not heard from yet None
        out.append(Capture.of(k, k / 30.0, true_q, prior, targets if k else [targets[0], None]))
    return out


def test_a_capture_travels_as_plain_floats_and_comes_back_as_the_same_arrays():
    q = [np.array([14.0, 1.2, 0.9]) + 1e-13, np.array([12.5, -1.1, -0.7])]
    c = Capture.of(3, 0.1, q, [2 * v for v in q], [q[0], None])
    assert all(type(v) is float for values in c.true_q + c.prior for v in values)
    back = c.arrays()
    for got, sent in zip(back.true_q + back.prior, q + [2 * v for v in q], strict=True):
        assert isinstance(got, np.ndarray) and np.array_equal(got, sent)  # exactly
    assert back.targets[1] is None and np.array_equal(back.targets[0], q[0])
    assert Capture.of(0, 0.0, q, q, None).arrays().targets is None


def test_the_worker_process_gives_what_the_local_camera_gives_bit_for_bit(config):
    captures = _captures(config, 4)
    results = {}
    for kind in (LocalCamera, CameraProcess):
        with kind(config, 3, record=True) as cam:
            for c in captures[:2]:  # two in flight, as the loop has them
                cam.capture(c)
            got = [cam.result()]
            for c in captures[2:]:
                cam.capture(c)
                got.append(cam.result())
            got.append(cam.result())
        results[kind] = got
    local, worker = results[LocalCamera], results[CameraProcess]
    assert [r.frame for r in worker] == [0, 1, 2, 3]
    for a, b in zip(local, worker, strict=True):
        assert a.frame == b.frame and a.time_s == b.time_s
        for ea, eb in zip(a.estimates, b.estimates, strict=True):
            assert ea.valid == eb.valid and ea.reason == eb.reason
            np.testing.assert_array_equal(ea.q, eb.q)
            np.testing.assert_array_equal(ea.cov_tip, eb.cov_tip)
        for pa, pb in zip(a.pixels, b.pixels, strict=True):
            np.testing.assert_array_equal(pa, pb)
        assert a.image_jpeg == b.image_jpeg and a.view_jpeg == b.view_jpeg
        image = cv2.imdecode(np.frombuffer(a.image_jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (config.camera.height_px, config.camera.width_px, 3)
    assert any(e.valid for r in worker for e in r.estimates)


def test_the_points_camera_in_its_worker_gives_what_it_gives_locally(ideal_config):
    """True projections plus noise, and the tracker: the same in either process, and the
    noise its own stream of the seed (another seed, other pixels; in the exact world, the
    same world for every seed, so the difference is the noise alone)."""
    config = ideal_config
    captures = _captures(config, 3)
    results = {}
    for kind, seed in ((LocalCamera, 3), (CameraProcess, 3), (LocalCamera, 4)):
        with kind(config, seed, record=True, kind="points") as cam:
            got = []
            for c in captures:
                cam.capture(c)
                got.append(cam.result())
        results[kind, seed] = got
    local, worker = results[LocalCamera, 3], results[CameraProcess, 3]
    for a, b, other in zip(local, worker, results[LocalCamera, 4], strict=True):
        assert a.image_jpeg is None and a.view_jpeg is None
        for ea, eb in zip(a.estimates, b.estimates, strict=True):
            assert ea.valid and eb.valid
            np.testing.assert_array_equal(ea.q, eb.q)
        for pa, pb, po in zip(a.pixels, b.pixels, other.pixels, strict=True):
            np.testing.assert_array_equal(pa, pb)
            assert np.all(np.isfinite(pa)) and not np.array_equal(pa, po)
            assert np.abs(pa - po).max() < 6 * config.pixel_sigma_px  # noise, not a shift
        assert a.true_tips[0].shape == (3,)
    with pytest.raises(ValueError, match="unknown kind 'video'"):
        CameraProcess(config, 0, record=False, kind="video")


@pytest.mark.parametrize("camera", ["render", "points"])
def test_a_run_is_the_same_with_the_camera_in_its_own_process(config, camera):
    runs = [sim.run_once(config, sim.SimOptions(duration_s=1.5, seed=2, camera_process=p,
                                                camera=camera),
                         feedback=True) for p in (True, False)]
    for key in ("setpoint", "motor", "true", "prior"):
        np.testing.assert_array_equal(getattr(runs[0].log, key), getattr(runs[1].log, key))
    assert len(runs[0].estimates) == len(runs[1].estimates) > 60
    for a, b in zip(runs[0].estimates, runs[1].estimates, strict=True):
        assert (a.capture_s, a.instrument, a.valid) == (b.capture_s, b.instrument, b.valid)
        np.testing.assert_array_equal(a.tip, b.tip)


def test_the_run_can_wait_for_the_worker_to_start_before_its_clock(config):
    c = _captures(config, 1)[0]
    with CameraProcess(config, 0, record=False) as cam:
        cam.wait_ready()
        cam.wait_ready()  # once ready, at once
        cam.capture(c)
        assert cam.result().frame == 0
    with CameraProcess(config, 0, record=False) as cam:
        cam.capture(c)
        with pytest.raises(WorkerError, match="before the first capture"):
            cam.wait_ready()


def test_a_failing_worker_is_reported_with_its_error(config):
    c = _captures(config, 1)[0]
    broken = Capture(0, 0.0, [np.zeros(2)] * len(c.true_q), c.prior, None)  # q of 2 joints
    with CameraProcess(config, 0, record=False) as cam:
        cam.capture(broken)
        with pytest.raises(WorkerError, match="the worker failed"):
            cam.result()


def test_a_failure_in_the_estimating_worker_is_reported_with_its_error(config):
    c = _captures(config, 1)[0]
    broken = Capture(0, 0.0, c.true_q, [[1.0, 2.0]] * len(c.prior), None)  # prior of 2 joints
    with CameraProcess(config, 0, record=False) as cam:
        cam.capture(broken)  # rendered fine; the tracker fails on its prior
        with pytest.raises(WorkerError, match="the worker failed") as failure:
            cam.result()
        assert "_estimate_work" in str(failure.value)


def test_the_rendered_camera_works_in_two_processes_that_close_with_it(config):
    c = _captures(config, 1)[0]
    with CameraProcess(config, 0, record=False) as cam:
        assert [p.name for p in cam._processes] == ["endoservo-sim-render",
                                                    "endoservo-sim-estimate"]
        cam.wait_ready()
        cam.capture(c)
        assert cam.result().frame == 0
    assert not any(p.is_alive() for p in cam._processes)
    assert all(p.exitcode == 0 for p in cam._processes)  # ended by the None, not killed
    with CameraProcess(config, 0, record=False, kind="points") as cam:
        assert len(cam._processes) == 1


def test_an_estimating_worker_that_dies_is_reported_with_its_exit_code(config):
    with CameraProcess(config, 0, record=False) as cam:
        cam.capture(_captures(config, 1)[0])
        cam.result()
        estimating = cam._processes[1]
        estimating.kill()
        estimating.join()
        cam.capture(_captures(config, 1)[0])  # rendered, and nobody to estimate it
        with pytest.raises(WorkerError, match=r"endoservo-sim-estimate died \(exit code -9\)"):
            cam.result()


def test_a_worker_that_dies_is_reported_with_its_exit_code(config):
    with CameraProcess(config, 0, record=False) as cam:
        cam.capture(_captures(config, 1)[0])
        cam.result()
        cam._process.kill()
        cam._process.join()
        with pytest.raises(WorkerError, match=r"died \(exit code -9\)"):
            cam.capture(_captures(config, 1)[0])  # the pipe to it is broken
    with CameraProcess(config, 0, record=False) as cam:
        cam.wait_ready()  # then idle, waiting for a capture: stopped there, it takes none
        os.kill(cam._process.pid, signal.SIGSTOP)
        cam.capture(_captures(config, 1)[0])  # sent, and the worker dies before taking it
        cam._process.kill()
        cam._process.join()
        with pytest.raises(WorkerError, match=r"died \(exit code -9\)"):
            cam.result()


def test_the_worker_refuses_more_frames_in_flight_than_a_latency_allows(config):
    c = _captures(config, 1)[0]
    with CameraProcess(config, 0, record=True) as cam:
        with pytest.raises(WorkerError, match="no frame captured"):
            cam.result()
        for _ in range(MAX_IN_FLIGHT):
            cam.capture(c)
        with pytest.raises(WorkerError, match="frames in flight"):
            cam.capture(c)
        assert cam.result().frame == 0  # what was captured is still delivered

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from estimator import CameraIntrinsics, CameraModelError, make_camera


def _points(rng, n=2000):
    # the whole field of view the endoscope sees, out to 1-80 mm
    z = rng.uniform(1.0, 80.0, n)
    xy = rng.uniform(-1.5, 1.5, (n, 2)) * z[:, None]
    return np.c_[xy, z]


def _opencv(camera, P):
    K = camera.intrinsics.K
    D = np.array(camera.intrinsics.distortion)
    if camera.intrinsics.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        uv, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_projection_agrees_with_opencv(name, request):
    camera = request.getfixturevalue(name)
    P = _points(np.random.default_rng(1))
    uv, valid = camera.project(P)
    assert valid.sum() > 1000
    np.testing.assert_allclose(uv[valid], _opencv(camera, P[valid]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_projection_jacobian_matches_differences(name, request):
    camera = request.getfixturevalue(name)
    P = _points(np.random.default_rng(2), 300)
    uv, J, valid = camera.project_jacobian(P)
    h = 1e-6
    Jn = np.stack([(camera.project(P + h * e)[0] - camera.project(P - h * e)[0]) / (2 * h)
                   for e in np.eye(3)], axis=-1)
    ok = valid & np.all(np.isfinite(Jn), axis=(1, 2))
    np.testing.assert_allclose(J[ok], Jn[ok], atol=1e-5 * np.abs(J[ok]).max())


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_undistortion_round_trips(name, request):
    camera = request.getfixturevalue(name)
    P = _points(np.random.default_rng(3))
    uv, valid = camera.project(P)
    n, ok = camera.undistort(uv[valid])
    assert ok.all()
    np.testing.assert_allclose(n, P[valid, :2] / P[valid, 2:], atol=1e-10)
    # every pixel of the sensor has a preimage and round-trips
    grid = np.stack(np.meshgrid(np.arange(0, 720, 7.5), np.arange(0, 576, 7.5)), -1)
    n, ok = camera.undistort(grid.reshape(-1, 2))
    assert ok.all()
    np.testing.assert_allclose(camera.distort(n), grid.reshape(-1, 2), atol=1e-8)


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_scalar_undistortion_agrees_with_the_vectorised_one(name, request):
    camera = request.getfixturevalue(name)
    rng = np.random.default_rng(4)
    uv = rng.uniform([0, 0], [719, 575], (300, 2))
    n, _ = camera.undistort(uv)
    D = camera.distortion_jacobian(n)
    for k in range(len(uv)):
        x, y, d00, d01, d10, d11 = camera.undistort_point(*uv[k])
        np.testing.assert_allclose([x, y], n[k], atol=1e-12)
        np.testing.assert_allclose([[d00, d01], [d10, d11]], D[k], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_scalar_projection_agrees_with_the_vectorised_one(name, request):
    camera = request.getfixturevalue(name)
    P = _points(np.random.default_rng(6), 500)
    P[:5] = [[1.0, 2.0, -5.0], [0.0, 0.0, 0.0], [np.nan, 1.0, 10.0], [1.0, 1.0, np.inf],
             [0.0, 0.0, 20.0]]  # behind, at the camera, not finite; on the optical axis
    uv, J, valid = camera.project_jacobian(P)
    assert 0 < valid.sum() < len(P)  # the far corners lie outside a pinhole's domain
    for k in range(len(P)):
        got, with_j = camera.project_point(*P[k]), camera.project_point(*P[k], jacobian=True)
        assert (got is not None) == valid[k] == (with_j is not None), k
        if valid[k]:
            np.testing.assert_allclose(got, uv[k], rtol=0, atol=1e-9)
            np.testing.assert_allclose(with_j[:2], uv[k], rtol=0, atol=1e-9)
            np.testing.assert_allclose(np.reshape(with_j[2:], (2, 3)), J[k], rtol=1e-9,
                                       atol=1e-9 * np.abs(J[k]).max())


def test_undistortion_agrees_with_opencv(fisheye, pinhole):
    rng = np.random.default_rng(5)
    uv = rng.uniform([40, 40], [680, 536], (200, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), fisheye.intrinsics.K,
                                      np.array(fisheye.intrinsics.distortion),
                                      criteria=crit).reshape(-1, 2)
    np.testing.assert_allclose(fisheye.undistort(uv)[0], ref, atol=1e-8)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), pinhole.intrinsics.K,
                              np.array(pinhole.intrinsics.distortion), criteria=crit
                              ).reshape(-1, 2)
    np.testing.assert_allclose(pinhole.undistort(uv)[0], ref, atol=1e-8)


@pytest.mark.parametrize("name", ["fisheye", "pinhole"])
def test_points_behind_or_at_the_camera_are_invalid_not_wrapped(name, request):
    camera = request.getfixturevalue(name)
    P = np.array([[1.0, 2.0, -5.0], [0.0, 0.0, 0.0], [3.0, 0.0, -1e-9], [np.nan, 1.0, 10.0],
                  [1.0, 1.0, np.inf], [1.0, 2.0, 30.0]])
    uv, valid = camera.project(P)
    assert valid.tolist() == [False] * 5 + [True]
    assert np.isnan(uv[:5]).all() and np.isfinite(uv[5]).all()
    uv, J, valid = camera.project_jacobian(P)
    assert np.isnan(J[:5]).all() and np.isfinite(J[5]).all()


def test_pinhole_outside_its_one_to_one_domain_is_invalid(pinhole):
    # strong barrel distortion folds over past max_radius: such points must not project
    r = pinhole.max_radius
    uv, valid = pinhole.project(np.array([[0.99 * r, 0.0, 1.0], [1.01 * r, 0.0, 1.0]]))
    assert valid.tolist() == [True, False]
    assert pinhole.undistort_point(1e6, 288.0) is None


def test_fisheye_field_of_view(fisheye):
    assert 120.0 <= fisheye.diagonal_fov_deg() <= 140.0
    # beyond 90 degrees a pinhole-style normalisation is meaningless: a wide pixel far out
    # in the corner still undistorts to a finite direction in front of the camera
    n, ok = fisheye.undistort(np.array([[0.0, 0.0], [719.0, 575.0]]))
    assert ok.all() and np.isfinite(n).all()


@pytest.mark.parametrize("model, terms", [("pinhole", (0.1, 0.0, 0.0, 0.0)),
                                          ("fisheye", (0.1, 0.0, 0.0)), ("kb8", (0.0,) * 4)])
def test_bad_intrinsics_are_refused(model, terms):
    with pytest.raises(CameraModelError):
        make_camera(CameraIntrinsics(model, 720, 576, 400, 400, 360, 288, terms))


# -- the per-point maps and the vectorised ones: one model, two paths, held equal ----------

_small = st.floats(-1.0, 1.0)


@st.composite
def _cameras(draw):
    model = draw(st.sampled_from(["fisheye", "pinhole"]))
    f = draw(st.floats(200.0, 800.0))
    if model == "fisheye":
        dist = (0.05 * draw(_small), 0.01 * draw(_small), 0.005 * draw(_small),
                0.002 * draw(_small))
    else:
        dist = (0.3 * draw(_small), 0.1 * draw(_small), 0.01 * draw(_small),
                0.01 * draw(_small), 0.05 * draw(_small))
    intrinsics = CameraIntrinsics(model, 720, 576, f, f * draw(st.floats(0.95, 1.05)),
                                  360.0 + 20 * draw(_small), 288.0 + 20 * draw(_small), dist)
    try:
        return make_camera(intrinsics)
    except CameraModelError:
        assume(False)


_point = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(0.5, 100.0))


@settings(max_examples=150, deadline=None)
@given(_cameras(), _point)
def test_a_point_projects_the_same_by_both_paths(camera, p):
    P = np.array([p[0] * p[2], p[1] * p[2], p[2]])
    uv, J, valid = camera.project_jacobian(P[None])
    got = camera.project_point(*P, jacobian=True)
    assert (got is not None) == bool(valid[0])
    if got is not None:
        np.testing.assert_allclose(got[:2], uv[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.reshape(got[2:], (2, 3)), J[0], rtol=1e-9,
                                   atol=1e-9 * np.abs(J[0]).max())


@settings(max_examples=150, deadline=None)
@given(_cameras(), st.floats(0.0, 719.0), st.floats(0.0, 575.0))
def test_a_pixel_undistorts_the_same_by_both_paths(camera, u, v):
    n, ok = camera.undistort(np.array([[u, v]]))
    got = camera.undistort_point(u, v)
    assert (got is not None) == bool(ok[0])
    if got is not None:
        # (near a fisheye's 90 deg the normalised coordinates reach hundreds: relative there)
        np.testing.assert_allclose(got[:2], n[0], rtol=1e-12, atol=1e-11)
        D = camera.distortion_jacobian(n)[0]
        np.testing.assert_allclose(np.reshape(got[2:], (2, 2)), D, rtol=1e-9, atol=1e-9)

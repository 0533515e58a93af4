import numpy as np

from estimator import sym3


def _upper(A):
    return tuple(A[np.triu_indices(3)])


def test_inverse_adjugate_and_product_are_numpy_s():
    rng = np.random.default_rng(4)
    for _ in range(200):
        M = rng.normal(size=(3, 3)) * rng.uniform(0.01, 100.0, 3)
        A = M @ M.T + 1e-3 * np.eye(3)
        adj, det = sym3.adjugate(_upper(A))
        np.testing.assert_allclose(det, np.linalg.det(A), rtol=1e-8)
        np.testing.assert_allclose(sym3.inverse(_upper(A)), _upper(np.linalg.inv(A)),
                                   rtol=1e-7, atol=1e-10 * np.abs(np.linalg.inv(A)).max())
        np.testing.assert_allclose(adj, _upper(np.linalg.inv(A) * np.linalg.det(A)),
                                   rtol=1e-7, atol=1e-9 * np.abs(adj).max())
        x = rng.normal(size=3)
        np.testing.assert_allclose(sym3.matvec(_upper(A), x), A @ x, rtol=1e-12, atol=1e-12)


def test_a_matrix_that_is_not_positive_definite_has_no_inverse():
    assert sym3.inverse((1.0, 0.0, 0.0, -1.0, 0.0, 1.0)) is None  # determinant -1
    assert sym3.inverse((1.0, 1.0, 0.0, 1.0, 0.0, 1.0)) is None  # singular
    assert sym3.inverse((float("nan"),) + (0.0,) * 5) is None

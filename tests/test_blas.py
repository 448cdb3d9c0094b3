"""The in-place rank-k updates of a covariance block: SciPy's BLAS through its Cython exports,
and the NumPy fallback used if a SciPy release stops exporting them, against plain NumPy."""

import numpy as np
import pytest

from slamcore import blas


@pytest.fixture(params=["native", "numpy fallback"])
def path(request, monkeypatch):
    if request.param == "numpy fallback":
        monkeypatch.setattr(blas, "_dsyrk", None)
        monkeypatch.setattr(blas, "_dsyr2k", None)
    elif not blas.NATIVE:
        pytest.skip("this SciPy exports no Cython BLAS: the fallback is what runs")
    return request.param


def test_updates_change_only_the_block_and_its_lower_triangle_matches_numpy(path):
    rng = np.random.default_rng(4)
    n, k, cap = 7, 3, 11
    buf = rng.normal(size=(cap, cap))
    before = buf.copy()
    a, b = rng.normal(size=(n, k)), rng.normal(size=(n, k))
    a.flags.writeable = False  # a factor is only read: a read-only one is taken too
    blas.syrk_lower(buf, n, a, -0.5)
    blas.syr2k_lower(buf, n, a, b, 2.0)
    want = before[:n, :n] - 0.5 * a @ a.T + 2.0 * (a @ b.T + b @ a.T)
    low = np.tril_indices(n)
    np.testing.assert_allclose(buf[:n, :n][low], want[low], rtol=1e-12, atol=1e-12)
    outside = np.ones((cap, cap), bool)
    outside[:n, :n] = False
    assert np.array_equal(buf[outside], before[outside])  # the rest of the buffer is untouched


def test_bad_shapes_are_refused(path):
    buf = np.zeros((4, 4))
    with pytest.raises(ValueError, match="block larger"):
        blas.syrk_lower(buf, 5, np.zeros((5, 1)), 1.0)
    with pytest.raises(ValueError, match="same number of columns"):
        blas.syr2k_lower(buf, 3, np.zeros((3, 1)), np.zeros((3, 2)), 1.0)
    buf.flags.writeable = False  # its memory is never written through a raw pointer
    with pytest.raises(ValueError, match="writable"):
        blas.syrk_lower(buf, 3, np.zeros((3, 1)), 1.0)
    assert not buf.any()


def test_the_filter_gives_the_same_estimates_on_either_path(monkeypatch):
    import json

    from nodes.inprocess import generate_inputs, run_estimator
    from schemas import Keys
    from tests.helpers import small_scenario

    keys = Keys("t")
    scenario = small_scenario()
    inputs = generate_inputs(scenario, keys)

    def poses():
        _, out = run_estimator(scenario, keys, inputs)
        return np.array([[json.loads(d)[f] for f in ("x", "y", "theta")] for k, d in out if k == keys.estimate_pose])

    native = poses()
    monkeypatch.setattr(blas, "_dsyrk", None)
    monkeypatch.setattr(blas, "_dsyr2k", None)
    np.testing.assert_allclose(poses(), native, rtol=0, atol=1e-9)

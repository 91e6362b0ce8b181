"""The in-place BLAS downdate touches exactly the lower triangle of the block it is given."""

from __future__ import annotations

import numpy as np
import pytest

from lineslam.slam import blas
from lineslam.slam.blas import syrk_lower_inplace


def _layout(a: np.ndarray, layout: str) -> np.ndarray:
    if layout == "C":
        return np.ascontiguousarray(a)
    if layout == "F":
        return np.asfortranarray(a)
    wide = np.zeros((a.shape[0], 2 * a.shape[1]))  # neither C- nor Fortran-contiguous
    wide[:, ::2] = a
    return wide[:, ::2]


@pytest.mark.parametrize("layout", ["C", "F", "strided"])
@pytest.mark.parametrize("use_blas", [True, False])
def test_syrk_updates_the_lower_triangle_of_a_block_in_place(
    use_blas: bool, layout: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    if not use_blas:
        monkeypatch.setattr(blas, "_DSYRK", None)
    elif blas._DSYRK is None:
        pytest.skip("scipy's cython_blas dsyrk is not loadable here")
    rng = np.random.default_rng(1)
    n, cap, k = 37, 50, 6
    buf = np.asfortranarray(rng.normal(size=(cap, cap)))
    before = buf.copy()
    a = _layout(rng.normal(size=(n, k)), layout)
    address = buf.ctypes.data
    syrk_lower_inplace(buf, n, a, -1.0)
    assert buf.ctypes.data == address
    want = before[:n, :n] - a @ a.T
    lower = np.tril_indices(n)
    np.testing.assert_allclose(buf[:n, :n][lower], want[lower], rtol=1e-12, atol=1e-12)
    upper = np.triu_indices(n, 1)
    assert np.array_equal(buf[:n, :n][upper], before[:n, :n][upper])
    assert np.array_equal(buf[n:], before[n:]) and np.array_equal(buf[:, n:], before[:, n:])


def test_syrk_gives_the_same_bits_for_rows_or_columns_contiguous() -> None:
    """A C-ordered factor goes to dsyrk as trans = "T", a Fortran one as "N": the filter's
    results must not depend on which."""
    if blas._DSYRK is None:
        pytest.skip("scipy's cython_blas dsyrk is not loadable here")
    rng = np.random.default_rng(2)
    for n, k in [(5, 1), (64, 10), (203, 6), (517, 12)]:
        buf = np.asfortranarray(rng.normal(size=(n + 3, n + 3)))
        other = buf.copy(order="F")
        a = rng.normal(size=(n, k))
        syrk_lower_inplace(buf, n, np.ascontiguousarray(a), -1.0)
        syrk_lower_inplace(other, n, np.asfortranarray(a), -1.0)
        assert np.array_equal(buf, other)


def test_syrk_refuses_a_c_ordered_buffer() -> None:
    with pytest.raises(ValueError):
        syrk_lower_inplace(np.zeros((4, 4)), 4, np.ones((4, 1)), -1.0)

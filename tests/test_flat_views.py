"""engine/flat_views: the same views as slicing and reshaping, bounds refused, owners kept alive."""
import gc
import weakref

import numba
import numpy as np
import pytest

from engine.flat_views import view2, view3


@numba.njit
def _both(flat, start, n):
    return view2(flat, start, n, 2), view3(flat, start, n, 2, 3)


@numba.njit
def _rows(flat, start, n):
    return view2(flat, start, n, 2)


@numba.njit
def _write(flat, start, n):
    view2(flat, start, n, 2)[n - 1, 1] = -1.0


def test_views_match_reshape_and_write_through():
    flat = np.arange(100.0)
    two, three = _both(flat, 10, 7)
    assert np.array_equal(two, flat[10:24].reshape((7, 2)))
    assert np.array_equal(three, flat[10:52].reshape((7, 2, 3)))
    assert two.flags.c_contiguous and three.flags.c_contiguous
    _write(flat, 10, 7)
    assert flat[23] == -1.0


def test_int_views_and_empty():
    flat = np.arange(12, dtype=np.int64)
    two, three = _both(flat, 0, 0)
    assert two.shape == (0, 2) and three.shape == (0, 2, 3)
    two, _ = _both(flat, 2, 1)
    assert two.dtype == np.int64 and two.tolist() == [[2, 3]]


@pytest.mark.parametrize("start, n", [(95, 3), (-1, 1), (0, -1)])
def test_out_of_bounds_refused(start, n):
    with pytest.raises(IndexError):
        _both(np.zeros(100), start, n)


def test_view_keeps_its_owner_alive_and_lets_it_go():
    flat = np.arange(20.0)
    owner = weakref.ref(flat)
    two = _rows(flat, 4, 3)
    del flat
    gc.collect()
    assert owner() is not None  # the view holds the flat array, as a slice does
    assert two.tolist() == [[4.0, 5.0], [6.0, 7.0], [8.0, 9.0]]
    del two
    gc.collect()
    assert owner() is None  # ... and only while it lives: no reference leaks

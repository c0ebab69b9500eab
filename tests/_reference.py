"""Independent references shared by the test files (scipy, one segment at a time)."""

import numpy as np
from scipy.optimize import isotonic_regression


def ref_pav(y, w, start=None):
    """scipy on each segment; block ids from scipy's block boundaries."""
    y = np.asarray(y, np.float64)
    w = np.asarray(w, np.float64)
    n = y.size
    start = np.zeros(n, bool) if start is None else np.asarray(start, bool)
    bounds = [0, *(np.flatnonzero(start[1:]) + 1), n]
    x = np.empty(n)
    bid = np.empty(n, np.int64)
    nblocks = 0
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        r = isotonic_regression(y[a:b], weights=w[a:b])
        x[a:b] = r.x
        lengths = np.diff(r.blocks)
        bid[a:b] = nblocks + np.repeat(np.arange(lengths.size), lengths)
        nblocks += lengths.size
    return x, bid

"""DAQP as the reference minimiser of the shield's QPs in the tests (not a test module)."""

from ctypes import c_int

import numpy as np


def daqp_minimiser(G, h, r):
    """``(x, flag)``: DAQP's ``argmin ||u - r||^2`` s.t. ``G u <= h`` (flag 1: optimal)."""
    import daqp

    m = G.shape[1]
    x, _, flag, _ = daqp.solve(2.0 * np.eye(m), -2.0 * r, np.ascontiguousarray(G), h,
                               -1e30 * np.ones(len(h)), np.zeros(len(h), dtype=c_int))
    return x, flag

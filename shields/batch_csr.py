"""Compressed rows for the batched shield's QP (:mod:`shields.batch_qp`): the names it
has always imported from here, which are the kernels of :mod:`shields.qpkernels` (the
one implementation, shared with the single shield's :meth:`Problem.solve`).

``G`` (R, m) as compressed rows ``rp`` (R + 1,), ``ci``, ``cv`` (:func:`to_csr`); a
row's dot product (:func:`_row_dot`) and 1-norm (:func:`row_l1`); the residual
``max_i (G u - h)_i`` over all rows (:func:`csr_residual` = ``qpkernels.residual``) or
a candidate list (:func:`cand_residual`); the rows by column (:func:`column_index`,
for the dual QP's row skipping); :func:`csr_prefilter` (=
``qpkernels.prefilter``: ``u = r`` itself, the one-row or box projection), which leaves
each row's residual at ``r`` behind for :func:`shields.batch_qp.dual_qp`.
"""

from __future__ import annotations

import numpy as np

from shields.qpkernels import _row_dot, cand_residual, row_l1, to_csr  # noqa: F401
from shields.qpkernels import prefilter as csr_prefilter
from shields.qpkernels import residual as csr_residual

__all__ = ["to_csr", "column_index", "csr_residual", "cand_residual", "csr_prefilter",
           "row_l1"]


def column_index(rp: np.ndarray, ci: np.ndarray, m: int):
    """The compressed rows ``rp, ci`` by column: ``(cp, cr, ck)``, column ``j``'s entries
    at ``cr[cp[j]:cp[j + 1]]`` (their rows, ascending) and ``ck`` (their places in ``ci``
    and ``cv``). A row pattern is fixed per objective, so this is built once, not per step.
    """
    rp = np.asarray(rp, np.intp)
    nnz = int(rp[-1])
    cols = np.asarray(ci, np.intp)[:nnz]
    if nnz and (cols.min() < 0 or cols.max() >= m):
        raise ValueError(f"column_index: column indices must be in [0, {m}), got "
                         f"[{cols.min()}, {cols.max()}]")
    ck = np.argsort(cols, kind="stable").astype(np.intp)
    cr = np.repeat(np.arange(len(rp) - 1, dtype=np.intp), np.diff(rp))[ck]
    cp = np.zeros(m + 1, np.intp)
    np.cumsum(np.bincount(cols, minlength=m), out=cp[1:])
    return cp, cr, ck

"""Compressed rows for the batched shield's QP (:mod:`shields.batch_qp`): the names it
has always imported from here, which are the kernels of :mod:`shields.qpkernels` (the
one implementation, shared with the single shield's :meth:`Problem.solve`).

``G`` (R, m) as compressed rows ``rp`` (R + 1,), ``ci``, ``cv`` (:func:`to_csr`); a
row's dot product (:func:`_row_dot`) and 1-norm (:func:`row_l1`); the residual
``max_i (G u - h)_i`` over all rows (:func:`csr_residual` = ``qpkernels.residual``) or
a candidate list (:func:`cand_residual`); :func:`csr_prefilter` (=
``qpkernels.prefilter``: ``u = r`` itself, the one-row or box projection), which leaves
each row's residual at ``r`` behind for :func:`shields.batch_qp.dual_qp`.
"""

from __future__ import annotations

from shields.qpkernels import _row_dot, cand_residual, row_l1, to_csr  # noqa: F401
from shields.qpkernels import prefilter as csr_prefilter
from shields.qpkernels import residual as csr_residual

__all__ = ["to_csr", "csr_residual", "cand_residual", "csr_prefilter", "row_l1"]

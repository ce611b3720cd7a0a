"""Lasso-type constrained reachability sequences: Algorithm 1 of the paper.

Implements Definition 5 (constrained reachability objective ``R(Sigma, Gamma)``),
Definition 6 (lasso-type sequence ``(R_1 ... R_p)(R_{p+1} ... R_{p+l})^omega``, and the
zero-prefix form of eq. (17) when ``p = 0``), the lasso template ``O_2, O_3`` of Definition 7
and Algorithm 1 ("Lasso-type Reachability Sequence Generator"). Sets are kept as literal
sets, ``Sigma_i = [[sigma_1 & sigma_2 ...]]`` and ``Gamma_i`` likewise (Definition 3,
proposition set); an empty literal set is the whole state space (a trivially true goal, or
no constraint).

With ``k = |I_2|`` and ``l = max(|I_3|, 1)``:

* ``J_4`` nonempty: ``p = k + 1``; ``Gamma_i = psi_2^{O_2(i)}``, ``Sigma_i = psi_1`` for
  ``i < p``; ``Gamma_p = psi_4``, ``Sigma_p = psi_1``; suffix ``Gamma_{p+i} = psi_3^{O_3(i)}``
  with ``Sigma_{p+i} = psi_1 & psi_4`` (or ``psi_4`` when ``J_1`` is empty; both give the
  literal set ``J_1 | J_4``).
* ``J_4`` empty: ``p = k`` (possibly 0, eq. (17)); ``Gamma_i = psi_2^{O_2(i)}``,
  suffix ``Gamma_{p+i} = psi_3^{O_3(i)}``, all ``Sigma_i = psi_1``.

When ``I_3`` is empty the suffix is one "hold" objective with an empty goal, as the paper's
example ``(R_1 R_2)(R_3)^omega`` with ``R_3 = R(C, {})``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from cbf_envs.spec import Literal, Spec, format_conjunction, parse_spec

__all__ = ["Lasso", "Objective", "check_sequence", "lasso_sequence"]


def _set_str(lits: frozenset[Literal]) -> str:
    return "{" + ", ".join(str(x) for x in sorted(lits)) + "}"


@dataclass(frozen=True)
class Objective:
    """A constrained reachability objective ``R_{index+1}(Sigma, Gamma)`` (Definition 5).

    Attributes
    ----------
    index : int
        0-based position in the lasso; the paper's ``R_{index+1}``.
    sigma : frozenset of Literal
        Safety literals, ``Sigma = [[conjunction]]``; empty means the whole space.
    gamma : frozenset of Literal
        Goal literals, ``Gamma``; empty is a trivially true goal (a "stay safe" hold).
    in_suffix : bool
        Whether the objective belongs to the repeated suffix.
    """

    index: int
    sigma: frozenset[Literal]
    gamma: frozenset[Literal]
    in_suffix: bool

    @property
    def name(self) -> str:
        """Paper name, ``"R1"``, ``"R2"``, ..."""
        return f"R{self.index + 1}"

    @property
    def goal_text(self) -> str:
        """Canonical conjunction of the goal, e.g. ``"r1.A & r2.B"`` (``"true"`` if empty)."""
        return format_conjunction(self.gamma)

    def __str__(self) -> str:
        return f"{self.name}(Sigma={_set_str(self.sigma)}, Gamma={_set_str(self.gamma)})"


@dataclass(frozen=True)
class Lasso:
    """A lasso-type constrained reachability sequence (Definition 6).

    Attributes
    ----------
    spec : Spec
        The specification the lasso was built from.
    prefix, suffix : tuple of Objective
        ``R_1 .. R_p`` and ``R_{p+1} .. R_{p+l}``; the suffix has at least one objective.
    reach_order, recur_order : tuple of int
        The lasso template ``O_2`` and ``O_3`` (Definition 7), 0-based indices into
        ``spec.reach`` and ``spec.recur``.
    """

    spec: Spec
    prefix: tuple[Objective, ...]
    suffix: tuple[Objective, ...]
    reach_order: tuple[int, ...]
    recur_order: tuple[int, ...]

    @property
    def objectives(self) -> tuple[Objective, ...]:
        """All objectives, prefix then suffix."""
        return self.prefix + self.suffix

    @property
    def p(self) -> int:
        """Prefix length ``p``."""
        return len(self.prefix)

    @property
    def l(self) -> int:  # noqa: E743 -- the paper's symbol
        """Suffix length ``l = max(|I_3|, 1)``."""
        return len(self.suffix)

    def next_index(self, i: int) -> int:
        """Index of the objective after ``i``: ``i + 1``, or ``p`` after the last one."""
        n = self.p + self.l
        if not 0 <= i < n:
            raise IndexError(f"objective index {i} out of range 0..{n - 1}")
        return i + 1 if i + 1 < n else self.p

    def __str__(self) -> str:
        pre = " ".join(o.name for o in self.prefix)
        suf = " ".join(o.name for o in self.suffix)
        return (f"({pre})" if pre else "") + f"({suf})^omega"

    def describe(self) -> str:
        """Multi-line description: the lasso, then one objective per line."""
        lines = [f"spec:  {self.spec}", f"lasso: {self} (p={self.p}, l={self.l})"]
        for o in self.objectives:
            lines.append(f"  {'suffix' if o.in_suffix else 'prefix'} {o}")
        return "\n".join(lines)


def _order(order: Sequence[int] | None, n: int, name: str, what: str) -> tuple[int, ...]:
    """Validate a lasso template enumeration (Definition 7) as a permutation of ``0..n-1``."""
    if order is None:
        return tuple(range(n))
    if isinstance(order, (str, bytes)) or not isinstance(order, Sequence):
        raise ValueError(f"{name} must be a sequence of ints, got {type(order).__name__}")
    out = []
    for x in order:
        if isinstance(x, bool) or not hasattr(x, "__index__"):
            raise ValueError(f"{name} must hold ints, got {x!r}")
        out.append(int(x))
    if sorted(out) != list(range(n)):
        span = f"0..{n - 1}" if n else "empty (the spec has none)"
        problems = []
        repeated = sorted({x for x in out if out.count(x) > 1})
        missing = sorted(set(range(n)) - set(out))
        outside = sorted({x for x in out if not 0 <= x < n})
        if repeated:
            problems.append(f"repeated {repeated}")
        if missing:
            problems.append(f"missing {missing}")
        if outside:
            problems.append(f"out of range {outside}")
        raise ValueError(f"{name} must be a permutation of {span} ({n} {what} term(s)); "
                         f"got {list(out)}: " + ", ".join(problems))
    return tuple(out)


def check_sequence(objectives: Sequence[Objective], p: int) -> None:
    """Check Definition 6 where it is checkable on literal sets.

    ``Gamma_j subset Sigma_{j+1}`` (and ``Gamma_{p+l} subset Sigma_{p+1}``) cannot be decided
    from literals alone; what can be checked is compatibility: no literal of ``Gamma_j`` has
    its negation in ``Sigma_{j+1}``, and every ``Sigma``/``Gamma`` lies in ``S(Pi_aug)``.

    Raises
    ------
    ValueError
        Naming the objectives and the clashing literal.
    """
    n = len(objectives)
    if n == 0 or not 0 <= p < n:
        raise ValueError(f"a lasso needs 0 <= p < n objectives, got p={p}, n={n}")
    for o in objectives:
        for part, lits in (("Sigma", o.sigma), ("Gamma", o.gamma)):
            for lit in lits:
                if lit.negate() in lits:
                    raise ValueError(f"{o.name}: {part} holds both '{lit.prop}' and "
                                     f"'!{lit.prop}'")
    for j, o in enumerate(objectives):
        nxt = objectives[j + 1] if j + 1 < n else objectives[p]
        for lit in sorted(o.gamma):
            if lit.negate() in nxt.sigma:
                raise ValueError(f"lasso sequence broken: goal of {o.name} needs '{lit}' but "
                                 f"the safety set of {nxt.name} requires '{lit.negate()}'")


def lasso_sequence(spec: Spec | str, reach_order: Sequence[int] | None = None,
                   recur_order: Sequence[int] | None = None) -> Lasso:
    """Build the lasso-type constrained reachability sequence (Algorithm 1).

    Parameters
    ----------
    spec : Spec or str
        The specification (text is parsed with :func:`cbf_envs.spec.parse_spec`).
    reach_order : sequence of int, optional
        ``O_2``: order in which the ``F`` targets are visited, a permutation of
        ``range(len(spec.reach))``; default textual order.
    recur_order : sequence of int, optional
        ``O_3``: order of the ``GF`` targets in the suffix; default textual order.

    Returns
    -------
    Lasso

    Raises
    ------
    SpecError
        If ``spec`` is text outside LTL_robotic.
    ValueError
        If an order is not a permutation, or the sequence breaks Definition 6.
    """
    if isinstance(spec, str):
        spec = parse_spec(spec)
    o2 = _order(reach_order, len(spec.reach), "reach_order", "F")
    o3 = _order(recur_order, len(spec.recur), "recur_order", "GF")
    k = len(o2)
    psi1, psi4 = spec.globe, spec.persist
    # Gamma_{p+i} = psi_3^{O_3(i)}, i = 1..l; with I_3 empty the single suffix goal is empty.
    suffix_goals = [spec.recur[j] for j in o3] or [frozenset()]
    sigma: list[frozenset[Literal]] = []
    gamma: list[frozenset[Literal]] = []
    if psi4:  # J_4 != {}
        p = k + 1
        if k != 0:
            gamma += [spec.reach[j] for j in o2]  # Gamma_i, i = 1..p-1
            sigma += [psi1] * (p - 1)
        gamma.append(psi4)  # Gamma_p
        sigma.append(psi1)  # Sigma_p
        gamma += suffix_goals
        if not psi1:  # J_1 = {}: Sigma_{p+i} = [[psi_4]]
            sigma += [psi4] * len(suffix_goals)
        else:  # Sigma_{p+i} = [[psi_1]] & [[psi_4]]
            sigma += [psi1 | psi4] * len(suffix_goals)
    else:
        p = k
        if p != 0:
            gamma += [spec.reach[j] for j in o2]
            gamma += suffix_goals
            sigma += [psi1] * (p + len(suffix_goals))
        else:  # zero prefix, eq. (17)
            gamma += suffix_goals
            sigma += [psi1] * len(suffix_goals)
    objs = tuple(Objective(i, sigma[i], gamma[i], i >= p) for i in range(len(gamma)))
    check_sequence(objs, p)
    return Lasso(spec=spec, prefix=objs[:p], suffix=objs[p:], reach_order=o2, recur_order=o3)

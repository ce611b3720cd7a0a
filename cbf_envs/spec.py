r"""Parser for the LTL_robotic fragment (Definition 2 of the paper).

A specification is ``phi = phi_globe & phi_reach & phi_rec & phi_act`` with
``phi_globe = G psi_1``, ``phi_reach = &_j F psi_2^j``, ``phi_rec = &_j GF psi_3^j`` and
``phi_act = FG psi_4``, where every ``psi`` is a conjunction of literals whose literal set
``J`` lies in ``S(Pi_aug)`` (Sec. III: no literal together with its negation).

Text syntax (Spot style)::

    term     := G psi | F psi | GF psi | FG psi        (also "G F", "F G", [] <> []<> <>[] □ ◇)
    spec     := term (& term)*                          (also &&, /\, ∧; parentheses allowed)
    psi      := literal | ( psi (& psi)* )             (parentheses may nest)
    literal  := prop | !prop | ~prop | ¬prop | true     (! may repeat: !!a is a)
    prop     := ident | ident.ident                     ident = [A-Za-z_][A-Za-z0-9_]*

Decisions
---------
* The bare identifiers ``G F GF FG X U W R M`` are operator keywords (as in Spot) and can
  never be propositions; ``false`` is refused. A dotted name such as ``r1.X`` or ``r1.G``
  is always a proposition. Identifiers are ASCII; :func:`name_problem` says whether a
  robot, region or named-proposition name can be referenced (the loader uses it).
* At most :data:`MAX_DEPTH` (100) parentheses are open at any point; deeper nesting
  raises :class:`SpecError` (the parser is a recursive descent).
* ``true`` is the empty conjunction (``J = {}``): ``G (a & true)`` is ``G a`` and
  ``F true`` is a reach term with an empty target (met at once).
* Several ``G`` terms merge into one ``J_1``, several ``FG`` terms into one ``J_4``;
  repeated ``F``/``GF`` targets are kept once, in textual order.
* Beyond Definition 2, contradictions that make the spec unsatisfiable through the lasso of
  Definition 5 are refused: a reach, recurrence or persistence target contradicting ``J_1``,
  and a recurrence target contradicting ``J_4``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from cbf_envs.spec_syntax import (  # noqa: F401  (re-exported: cbf_envs.spec is the public face)
    _BINARY_KEYWORDS,
    _FRAGMENT,
    _IDENT,
    _IDENT_RE,
    _PROP_RE,
    _SYMBOLS,
    _TEMPORAL,
    _WORD_RE,
    MAX_DEPTH,
    RESERVED,
    Literal,
    SpecError,
    _bare_hint,
    _fail,
    _precheck,
    _q,
    _Tok,
    _tokenize,
    name_problem,
)

__all__ = [
    "Literal", "Spec", "SpecError", "format_conjunction", "parse_spec", "RESERVED",
    "MAX_DEPTH", "name_problem",
]


def format_conjunction(literals: Iterable[Literal]) -> str:
    """Canonical text of a conjunction: sorted literals joined by ``" & "``, or ``"true"``."""
    lits = sorted(literals)
    return " & ".join(str(x) for x in lits) if lits else "true"


def _operand(literals: frozenset[Literal]) -> str:
    text = format_conjunction(literals)
    return text if len(literals) <= 1 else f"({text})"


@dataclass(frozen=True)
class Spec:
    """A parsed LTL_robotic specification (Definition 2): literal sets ``J_1..J_4``."""

    globe: frozenset[Literal]
    reach: tuple[frozenset[Literal], ...]
    recur: tuple[frozenset[Literal], ...]
    persist: frozenset[Literal]
    text: str

    def propositions(self) -> frozenset[str]:
        """Return every proposition name used."""
        return frozenset(x.prop for x in self.literals())

    def literals(self) -> frozenset[Literal]:
        """Return every literal used."""
        out = set(self.globe) | set(self.persist)
        for j in (*self.reach, *self.recur):
            out |= j
        return frozenset(out)

    def __str__(self) -> str:
        parts = []
        if self.globe:
            parts.append(f"G {_operand(self.globe)}")
        parts += [f"F {_operand(j)}" for j in self.reach]
        parts += [f"GF {_operand(j)}" for j in self.recur]
        if self.persist:
            parts.append(f"FG {_operand(self.persist)}")
        return " & ".join(parts) if parts else "G true"



class _Parser:
    def __init__(self, text: str):
        self.text = text
        self.toks = _tokenize(text)
        _precheck(self.toks)
        self.pos = 0
        # (kind, [(Literal, col)], col of the operator)
        self.terms: list[tuple[str, list[tuple[Literal, int]], int]] = []

    @property
    def tok(self) -> _Tok:
        return self.toks[self.pos]

    def _advance(self) -> _Tok:
        t = self.toks[self.pos]
        self.pos += 1
        return t

    def parse(self) -> None:
        self._spec()
        t = self.tok
        if t.kind != "end":
            raise _fail(t.value, t.col, f"unexpected '{t.value}' after a complete term",
                        "join terms with '&'")

    def _spec(self) -> None:
        self._term()
        while self.tok.kind == "and":
            self._advance()
            if self.tok.kind in ("end", ")"):
                raise _fail("&", self.tok.col, "missing term after '&'",
                            "add a G/F/GF/FG term or remove the '&'")
            self._term()

    def _term(self) -> None:
        t = self.tok
        if t.kind == "(":
            self._advance()
            if self.tok.kind == ")":
                raise _fail("()", t.col, "empty parentheses", "put a term or literal inside")
            self._spec()
            self._expect_close(t)
        elif t.kind == "temporal":
            op = self._temporal()
            lits = self._operand(t)
            self.terms.append((op, lits, t.col))
        elif t.kind == "not":
            k = self.pos + 1
            while self.toks[k].kind in ("(", "not"):
                k += 1
            if self.toks[k].kind == "temporal":
                raise _fail("!", t.col, "negation of a temporal term",
                            "LTL_robotic negates only propositions; write e.g. 'G !a' for "
                            "'!F a' and 'F !a' for '!G a'")
            self._bare(t)
        elif t.kind == "prop":
            self._bare(t)
        elif t.kind == "end":
            raise _fail("end", t.col, "missing term at end of input", "add a G/F/GF/FG term")
        else:
            raise _fail(t.value, t.col, f"unexpected '{t.value}' where a term should start",
                        "a term starts with G, F, GF or FG")

    def _bare(self, t: _Tok) -> None:
        k = self.pos
        while self.toks[k].kind == "not":
            k += 1
        word = self.toks[k].value
        hint = _bare_hint(word)
        fix = (f"put it under a temporal operator, e.g. 'F {word}' (reach) or 'G {word}' "
               "(always)") if not hint else (
               "use one of G, F, GF, FG" if hint.startswith(";") else "write them apart")
        raise _fail("bare literal", t.col, f"bare literal '{word}'",
                    extra=f"is not an LTL_robotic term{hint}", fix=fix)

    def _expect_close(self, opener: _Tok) -> None:
        t = self.tok
        if t.kind != ")":
            raise _fail(t.value or "end", t.col, f"found {_q(t.value)} where ')' was expected",
                        extra=f"to close '(' at column {opener.col}",
                        fix="join literals with '&'")
        self._advance()

    def _temporal(self) -> str:
        first = self.tok
        ops = ""
        while self.tok.kind == "temporal":
            t = self._advance()
            if len(ops + t.value) > 2 or (ops + t.value) in ("GG", "FF"):
                raise _fail("nested temporal operator", t.col,
                            f"nested temporal operator '{t.value}' after '{ops}'",
                            "LTL_robotic allows only G, F, GF and FG in front of a "
                            "conjunction of literals")
            ops += t.value
        if self.tok.kind in ("end", "and", ")"):
            raise _fail(ops, first.col, f"temporal operator '{ops}' has no operand",
                        "follow it by a literal or a parenthesised conjunction")
        return ops

    def _operand(self, op_tok: _Tok) -> list[tuple[Literal, int]]:
        t = self.tok
        if t.kind != "(":
            return [self._literal()]
        self._advance()
        if self.tok.kind == ")":
            raise _fail("()", t.col, "empty parentheses", "put a literal inside, or 'true'")
        out = self._operand(op_tok)
        while self.tok.kind == "and":
            self._advance()
            if self.tok.kind in ("end", ")"):
                raise _fail("&", self.tok.col, "missing literal after '&'", "remove the '&'")
            out += self._operand(op_tok)
        self._expect_close(t)
        return out

    def _literal(self) -> tuple[Literal, int]:
        start = self.tok
        positive = True
        while self.tok.kind == "not":
            self._advance()
            positive = not positive
        t = self.tok
        if t.kind == "temporal":
            raise _fail("nested temporal operator", t.col,
                        f"nested temporal operator '{t.value}' inside an operand",
                        "LTL_robotic allows only conjunctions of literals under G/F/GF/FG")
        if t.kind == "(" and not positive:
            raise _fail("!", start.col, "negation of a parenthesised formula",
                        "negate single propositions only; !(a & b) is a disjunction")
        if t.kind == "(":
            raise _fail("(", t.col, "unexpected '('", "this parenthesis is not needed here")
        if t.kind != "prop":
            raise _fail(t.value or "end", t.col,
                        f"expected a literal, found {_q(t.value)}",
                        "write a proposition like 'a' or '!r1.O'")
        self._advance()
        if t.value == "true":
            if not positive:
                raise _fail("!true", start.col, "'!true' (false) is not supported",
                            "a conjunction containing false can never hold")
            return (Literal("true"), start.col)
        return (Literal(t.value, positive), start.col)


def _conj(lits: list[tuple[Literal, int]], what: str) -> frozenset[Literal]:
    seen: dict[Literal, int] = {}
    for lit, col in lits:
        if lit.prop == "true":
            continue
        if lit.negate() in seen:
            raise _fail("p & !p", col,
                        f"contradictory literals '{lit.negate()}' and '{lit}'",
                        extra=f"in {what}",
                        fix="a conjunction may not hold a proposition and its negation "
                        "(J must lie in S(Pi_aug)); drop one of them")
        seen.setdefault(lit, col)
    return frozenset(seen)


def _clash(target: frozenset[Literal], against: frozenset[Literal]) -> Literal | None:
    for lit in sorted(target):
        if lit.negate() in against:
            return lit
    return None


def parse_spec(text: str) -> Spec:
    """Parse an LTL_robotic specification (Definition 2) into its literal sets.

    Parameters
    ----------
    text : str
        Formula, e.g. ``"F r3.A & GF (r1.A & r2.B) & G (conn & !r1.O)"``.

    Returns
    -------
    Spec
        ``globe`` (J_1), ``reach`` (J_2^j), ``recur`` (J_3^j), ``persist`` (J_4).

    Raises
    ------
    SpecError
        For anything outside the fragment; the message names the construct and column.
    """
    _check_text(text)
    terms = _parse_terms(text)
    return _normal_form(terms, text)


def _check_text(text) -> None:
    if not isinstance(text, str):
        raise SpecError(f"specification must be a string, got {type(text).__name__}",
                        construct="type")
    if not text.strip():
        raise SpecError("empty specification: write e.g. 'F r1.A & G !r1.O'",
                        construct="empty")


def _parse_terms(text: str) -> list:
    """The parser's ``(operator, literals, column)`` terms of ``text``, in textual order."""
    try:
        parser = _Parser(text)
        parser.parse()
    except RecursionError:  # pragma: no cover - MAX_DEPTH keeps the descent shallow
        raise SpecError("specification nested too deeply: remove redundant parentheses",
                        construct="depth") from None
    return parser.terms


_TERM_NAMES = {"G": "G (always)", "F": "F (reach)", "GF": "GF (recurrence)",
               "FG": "FG (persistence)"}


def _normal_form(terms: list, text: str) -> Spec:
    """Definition 2's literal sets from the terms: G and FG terms merged into ``J_1`` and
    ``J_4``, F and GF targets kept once each, and no target contradicting ``J_1`` / ``J_4``.
    """
    globe_l: list[tuple[Literal, int]] = []
    persist_l: list[tuple[Literal, int]] = []
    reach: list[tuple[frozenset[Literal], int]] = []
    recur: list[tuple[frozenset[Literal], int]] = []
    for op, lits, col in terms:
        j = _conj(lits, f"the {_TERM_NAMES[op]} term at column {col}")
        if op == "G":
            globe_l += lits
        elif op == "FG":
            persist_l += lits
        elif op == "F":
            reach.append((j, col))
        else:
            recur.append((j, col))
    globe = _conj(globe_l, "the merged G (always) terms")
    persist = _conj(persist_l, "the merged FG (persistence) terms")
    _check_contradictions(globe, persist, persist_l, reach, recur)

    def dedup(items: list[tuple[frozenset[Literal], int]]) -> tuple[frozenset[Literal], ...]:
        return tuple(dict.fromkeys(j for j, _ in items))

    return Spec(globe=globe, reach=dedup(reach), recur=dedup(recur), persist=persist,
                text=text)


def _check_contradictions(globe, persist, persist_l, reach, recur) -> None:
    """Refuse a reach, recurrence or persistence target contradicting ``J_1``, and a
    recurrence target contradicting ``J_4`` (unsatisfiable through Definition 5's lasso).
    """
    checks = [(j, col, "reach target F", globe, "G") for j, col in reach]
    checks += [(j, col, "recurrence target GF", globe, "G") for j, col in recur]
    checks += [(j, col, "recurrence target GF", persist, "FG") for j, col in recur]
    for lit, col in persist_l:
        if lit in persist:
            checks.append((frozenset([lit]), col, "persistence target FG", globe, "G"))
    for target, col, what, against, other in checks:
        bad = _clash(target, against)
        if bad is not None:
            raise _fail("contradiction", col, f"{what} {_operand(target)}",
                        extra=f"needs '{bad}' but {other} requires '{bad.negate()}'",
                        fix="the specification is unsatisfiable; drop one of the two literals")


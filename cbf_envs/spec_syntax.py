"""The atoms of the LTL_robotic text syntax (:mod:`cbf_envs.spec` states the grammar and
parses): literals, tokens and the lexer.

A :class:`Literal` is a proposition or its negation (``r1.A``, ``!conn``). Words,
operator symbols (ASCII, Spot and Unicode spellings, longest first) and
parentheses become :class:`_Tok` tokens (:func:`_tokenize`); :func:`_precheck` refuses
unsupported operators and unbalanced or too deeply nested parentheses before the parser
runs. :class:`SpecError` (what every refusal raises, with the column and the construct)
and :func:`name_problem` (whether a name can be referenced from a spec) live here too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_IDENT_RE = re.compile(_IDENT)
_PROP_RE = re.compile(rf"{_IDENT}(\.{_IDENT})?")
_WORD_RE = re.compile(r"[A-Za-z0-9_]+(\.[A-Za-z0-9_]*)*")
_TEMPORAL = {"G": "G", "F": "F", "GF": "GF", "FG": "FG"}
_BINARY_KEYWORDS = {"U": "until", "W": "weak until", "R": "release", "M": "strong release"}
RESERVED = frozenset({"G", "F", "GF", "FG", "X", "U", "W", "R", "M", "true", "false"})
"""Bare words the lexer never reads as a proposition (a dotted ``r1.G`` is fine)."""
MAX_DEPTH = 100
"""Deepest nesting of parentheses :func:`parse_spec` accepts (a recursive descent)."""
_FRAGMENT = "LTL_robotic allows only conjunctions (&) of G/F/GF/FG terms over literals"
_SYMBOLS = [  # longest first
    ("<->", "unsupported", "equivalence"), ("<=>", "unsupported", "equivalence"),
    ("-->", "unsupported", "implication"), ("[]<>", "temporal", "GF"),
    ("<>[]", "temporal", "FG"), ("->", "unsupported", "implication"),
    ("=>", "unsupported", "implication"), ("||", "unsupported", "disjunction"),
    ("\\/", "unsupported", "disjunction"), ("&&", "and", "&"), ("/\\", "and", "&"),
    ("[]", "temporal", "G"), ("<>", "temporal", "F"), ("|", "unsupported", "disjunction"),
    ("∨", "unsupported", "disjunction"), ("→", "unsupported", "implication"),
    ("⇒", "unsupported", "implication"), ("↔", "unsupported", "equivalence"),
    ("⇔", "unsupported", "equivalence"), ("^", "unsupported", "exclusive or"),
    ("⊕", "unsupported", "exclusive or"), ("&", "and", "&"), ("∧", "and", "&"),
    ("□", "temporal", "G"), ("◇", "temporal", "F"), ("◊", "temporal", "F"),
    ("!", "not", "!"), ("~", "not", "!"), ("¬", "not", "!"), ("(", "(", "("), (")", ")", ")"),
]


class SpecError(ValueError):
    """Raised for text outside LTL_robotic.

    Attributes
    ----------
    column : int or None
        1-based column of the offending construct in the input, if known.
    construct : str
        Short name of the offending construct (e.g. ``"|"``, ``"nested temporal operator"``).
    """

    def __init__(self, message: str, column: int | None = None, construct: str = ""):
        super().__init__(message)
        self.column = column
        self.construct = construct


def _q(value: str) -> str:
    return f"'{value}'" if value else "end of input"


def _fail(construct: str, column: int | None, what: str, fix: str = "",
          extra: str = "") -> SpecError:
    where = f" at column {column}" if column is not None else ""
    msg = f"{what}{where}"
    if extra:
        msg += f" {extra}"
    if fix:
        msg += f": {fix}"
    return SpecError(msg, column=column, construct=construct)


def name_problem(name: object, bare: bool) -> str | None:
    """Why ``name`` cannot be referenced from a spec, or ``None`` if it can.

    The lexer reads ``[A-Za-z_][A-Za-z0-9_]*`` (ASCII) words, optionally ``word.word``;
    a bare word (a named proposition, ``bare=True``) must also not be one of
    :data:`RESERVED`. Robot and region names only occur dotted (``r1.A``, even ``r1.G``),
    so for them (``bare=False``) any ASCII identifier works.
    """
    if not isinstance(name, str) or not _IDENT_RE.fullmatch(name):
        return ("must be an identifier [A-Za-z_][A-Za-z0-9_]* (ASCII, what the spec lexer "
                "reads), like 'r1' or 'goal_A'")
    if bare and name in RESERVED:
        return (f"is a reserved word of the spec grammar ({' '.join(sorted(RESERVED))}); "
                "rename it, e.g. 'p_" + name + "'")
    return None

@dataclass
class _Tok:
    kind: str  # temporal, and, not, (, ), prop, keyword, unsupported, end
    value: str
    col: int


def _tokenize(text: str) -> list[_Tok]:
    toks: list[_Tok] = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
            continue
        for sym, kind, value in _SYMBOLS:
            if text.startswith(sym, i):
                # an unsupported token keeps its symbol and its name: "|\0disjunction"
                toks.append(_Tok(kind, f"{sym}\0{value}" if kind == "unsupported" else value,
                                 i + 1))
                i += len(sym)
                break
        else:
            m = _WORD_RE.match(text, i)
            if m is None:
                raise _fail(c, i + 1, f"unexpected character '{c}'",
                            "use G F GF FG, &, ! and parentheses over names like r1.A")
            word = m.group(0)
            if not _PROP_RE.fullmatch(word):
                raise _fail("identifier", i + 1, f"bad identifier '{word}'",
                            "a proposition is a name [A-Za-z_][A-Za-z0-9_]* or robot.region "
                            "like 'r1.A'")
            if word in _TEMPORAL:
                toks.append(_Tok("temporal", _TEMPORAL[word], i + 1))
            elif word in _BINARY_KEYWORDS or word in ("X", "false"):
                toks.append(_Tok("keyword", word, i + 1))
            else:
                toks.append(_Tok("prop", word, i + 1))
            i = m.end()
    toks.append(_Tok("end", "", n + 1))
    return toks


def _precheck(toks: list[_Tok]) -> None:
    """Refuse unsupported operators and unbalanced parentheses before parsing."""
    for t in toks:
        if t.kind == "unsupported":
            sym, name = t.value.split("\0")
            raise _fail(sym, t.col, f"unsupported operator '{sym}' ({name})", _FRAGMENT)
        if t.kind == "keyword":
            if t.value == "false":
                raise _fail("false", t.col, "constant 'false' is not supported",
                            "a conjunction containing false can never hold")
            name = "next" if t.value == "X" else _BINARY_KEYWORDS[t.value]
            raise _fail(t.value, t.col, f"unsupported operator '{t.value}' ({name})",
                        f"{_FRAGMENT}; '{t.value}' is reserved, name a region like "
                        f"'r1.{t.value}' instead")
    stack: list[int] = []
    for t in toks:
        if t.kind == "(":
            stack.append(t.col)
            if len(stack) > MAX_DEPTH:
                raise _fail("(", t.col, f"parentheses nested more than {MAX_DEPTH} deep",
                            "LTL_robotic needs no deep nesting; remove redundant parentheses")
        elif t.kind == ")":
            if not stack:
                raise _fail(")", t.col, "unbalanced parenthesis ')'", "remove it or add '('")
            stack.pop()
    if stack:
        raise _fail("(", stack[-1], "unbalanced parenthesis '('", "close it with ')'")


def _bare_hint(word: str) -> str:
    """Suggest a fix for a top-level word such as ``Fa`` or ``FF``."""
    if len(word) > 1 and set(word) <= {"G", "F"}:
        return f"; '{word}' is not an operator, only G, F, GF and FG are"
    for op in ("GF", "FG", "G", "F"):
        if word.startswith(op) and len(word) > len(op) and "." not in word[: len(op) + 1]:
            return f" (did you mean '{op} {word[len(op):]}'?)"
    return ""


@dataclass(frozen=True, order=True)
class Literal:
    """A literal of ``Pi_aug`` (Sec. III): a proposition or its negation ``!pi``."""

    prop: str
    positive: bool = True

    def __str__(self) -> str:
        return self.prop if self.positive else f"!{self.prop}"

    def negate(self) -> Literal:
        """Return the complementary literal (``neg neg pi = pi``)."""
        return Literal(self.prop, not self.positive)

    @property
    def robot(self) -> str | None:
        """Robot name of a ``robot.region`` proposition, else ``None``."""
        return self.prop.split(".", 1)[0] if "." in self.prop else None

    @property
    def region(self) -> str | None:
        """Region name of a ``robot.region`` proposition, else ``None``."""
        return self.prop.split(".", 1)[1] if "." in self.prop else None

    @classmethod
    def parse(cls, text: str) -> Literal:
        """Parse ``"r1.A"``, ``"!r1.A"`` (also ``~``/``¬``) or ``"conn"``."""
        s = text.strip()
        positive = True
        while s[:1] in ("!", "~", "¬"):
            positive = not positive
            s = s[1:].strip()
        if not _PROP_RE.fullmatch(s) or s in _TEMPORAL or s in _BINARY_KEYWORDS or s in (
            "X", "true", "false"
        ):
            raise SpecError(
                f"bad literal '{text}': expected 'prop' or '!prop' with prop like 'conn' or "
                "'r1.A'", construct="literal")
        return cls(s, positive)

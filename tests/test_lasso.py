import pytest

from cbf_envs.lasso import Lasso, Objective, check_sequence, lasso_sequence
from cbf_envs.spec import Literal, Spec, SpecError, parse_spec

EQ30 = ("F r3.A & F r3.B & F r3.C & GF (r1.A & r2.B) & GF (r1.C & r2.C) "
        "& G (conn & !r1.O & !r2.O & !r3.O)")


def S(*texts):
    return frozenset(Literal.parse(t) for t in texts)


def shape(lasso):
    return [(o.sigma, o.gamma, o.in_suffix) for o in lasso.objectives]


def test_lasso_visit_a_then_b_avoiding_c():
    lasso = lasso_sequence("F A & F B & G !C")
    assert str(lasso) == "(R1 R2)(R3)^omega"
    assert (lasso.p, lasso.l) == (2, 1)
    assert shape(lasso) == [(S("!C"), S("A"), False), (S("!C"), S("B"), False),
                            (S("!C"), frozenset(), True)]
    assert [o.name for o in lasso.objectives] == ["R1", "R2", "R3"]


def test_lasso_eq30_case_study():
    lasso = lasso_sequence(EQ30)
    sigma = S("conn", "!r1.O", "!r2.O", "!r3.O")
    assert (lasso.p, lasso.l) == (3, 2)
    assert str(lasso) == "(R1 R2 R3)(R4 R5)^omega"
    assert all(o.sigma == sigma for o in lasso.objectives)
    assert [o.gamma for o in lasso.objectives] == [
        S("r3.A"), S("r3.B"), S("r3.C"), S("r1.A", "r2.B"), S("r1.C", "r2.C")]
    assert [o.in_suffix for o in lasso.objectives] == [False, False, False, True, True]
    assert str(lasso.objectives[0]) == "R1(Sigma={conn, !r1.O, !r2.O, !r3.O}, Gamma={r3.A})"
    assert lasso.objectives[3].goal_text == "r1.A & r2.B"


def test_lasso_accepts_spec_object_and_keeps_it():
    spec = parse_spec("F a")
    lasso = lasso_sequence(spec)
    assert lasso.spec is spec and isinstance(lasso, Lasso)


# Every branch of Algorithm 1: J4 empty/non-empty x k = 0/k > 0 x |I3| = 0/1/2, J1 empty or not.
@pytest.mark.parametrize("globe", ["", "G g"])
@pytest.mark.parametrize("reach", ["", "F r1", "F r1 & F r2"])
@pytest.mark.parametrize("recur", ["", "GF c1", "GF c1 & GF c2"])
@pytest.mark.parametrize("persist", ["", "FG q"])
def test_lasso_algorithm1_branches(globe, reach, recur, persist):
    text = " & ".join(t for t in (globe, reach, recur, persist) if t) or "G true"
    lasso = lasso_sequence(text)
    k = reach.count("F ")
    n3 = recur.count("GF")
    psi1 = S("g") if globe else frozenset()
    psi4 = S("q") if persist else frozenset()
    reach_goals = [S(f"r{i + 1}") for i in range(k)]
    suffix_goals = [S(f"c{i + 1}") for i in range(n3)] or [frozenset()]
    if persist:  # p = k + 1, Gamma_p = psi4, suffix Sigma = psi1 & psi4 (or psi4)
        assert lasso.p == k + 1
        expected = [(psi1, g, False) for g in reach_goals] + [(psi1, psi4, False)]
        suffix_sigma = psi1 | psi4 if globe else psi4
        expected += [(suffix_sigma, g, True) for g in suffix_goals]
    else:  # p = k (zero prefix when k = 0)
        assert lasso.p == k
        expected = [(psi1, g, False) for g in reach_goals]
        expected += [(psi1, g, True) for g in suffix_goals]
    assert lasso.l == max(n3, 1)
    assert shape(lasso) == expected
    assert [o.index for o in lasso.objectives] == list(range(lasso.p + lasso.l))


def test_lasso_zero_prefix_str_and_next_index():
    lasso = lasso_sequence("GF a & GF b & G !o")
    assert str(lasso) == "(R1 R2)^omega"
    assert lasso.prefix == ()
    assert [lasso.next_index(i) for i in range(2)] == [1, 0]
    single = lasso_sequence("G !o")
    assert str(single) == "(R1)^omega" and single.next_index(0) == 0
    assert single.suffix[0].gamma == frozenset()


def test_lasso_next_index_wraps_to_first_suffix_objective():
    lasso = lasso_sequence(EQ30)
    assert [lasso.next_index(i) for i in range(5)] == [1, 2, 3, 4, 3]
    with pytest.raises(IndexError):
        lasso.next_index(5)
    with pytest.raises(IndexError):
        lasso.next_index(-1)


def test_lasso_persistence_only():
    lasso = lasso_sequence("FG a")
    assert str(lasso) == "(R1)(R2)^omega"
    assert shape(lasso) == [(frozenset(), S("a"), False), (S("a"), frozenset(), True)]


def test_lasso_custom_orders():
    lasso = lasso_sequence(EQ30, reach_order=[2, 0, 1], recur_order=(1, 0))
    assert [o.gamma for o in lasso.objectives] == [
        S("r3.C"), S("r3.A"), S("r3.B"), S("r1.C", "r2.C"), S("r1.A", "r2.B")]
    assert lasso.reach_order == (2, 0, 1) and lasso.recur_order == (1, 0)


def test_lasso_default_orders_are_textual():
    lasso = lasso_sequence(EQ30)
    assert lasso.reach_order == (0, 1, 2) and lasso.recur_order == (0, 1)
    assert lasso_sequence("G a").recur_order == ()


@pytest.mark.parametrize("reach_order,recur_order,pattern", [
    ([0, 0, 1], None, r"reach_order must be a permutation of 0\.\.2.*repeated \[0\]"),
    ([0, 1], None, r"reach_order.*missing \[2\]"),
    ([0, 1, 3], None, r"reach_order.*out of range \[3\]"),
    ([0, 1, 2, 0], None, r"reach_order.*repeated"),
    (None, [1], r"recur_order must be a permutation of 0\.\.1.*missing \[0\]"),
    (None, [0, 1, 2], r"recur_order.*out of range \[2\]"),
    (None, [0, -1], r"recur_order.*out of range \[-1\]"),
    ("012", None, r"reach_order must be a sequence of ints"),
    ([0, 1, 2.0], None, r"reach_order must hold ints"),
    ([True, False, 2], None, r"reach_order must hold ints"),
    (5, None, r"reach_order must be a sequence of ints"),
])
def test_lasso_rejects_bad_orders(reach_order, recur_order, pattern):
    with pytest.raises(ValueError, match=pattern):
        lasso_sequence(EQ30, reach_order=reach_order, recur_order=recur_order)


def test_lasso_rejects_order_when_spec_has_no_terms():
    with pytest.raises(ValueError, match=r"recur_order must be a permutation of empty"):
        lasso_sequence("G a", recur_order=[0])
    assert lasso_sequence("G a", recur_order=[]).l == 1


def test_lasso_bad_spec_text_raises_spec_error():
    with pytest.raises(SpecError, match="unsupported operator"):
        lasso_sequence("F a | F b")


def test_lasso_sequence_check_catches_hand_made_spec():
    # A Spec built by hand can bypass the parser's contradiction checks.
    spec = Spec(globe=S("!a"), reach=(S("a"),), recur=(), persist=frozenset(), text="bad")
    with pytest.raises(ValueError, match=r"goal of R1 needs 'a'.*R2 requires '!a'"):
        lasso_sequence(spec)


def test_check_sequence_wraps_suffix_and_checks_consistency():
    r1 = Objective(0, frozenset(), S("a"), False)
    r2 = Objective(1, S("b"), S("!b"), True)
    with pytest.raises(ValueError, match=r"goal of R2 needs '!b'.*R2 requires 'b'"):
        check_sequence([r1, r2], 1)
    bad = Objective(0, S("a", "!a"), frozenset(), True)
    with pytest.raises(ValueError, match="Sigma holds both"):
        check_sequence([bad], 0)
    with pytest.raises(ValueError, match="0 <= p < n"):
        check_sequence([r1], 1)


def test_lasso_describe_lists_each_objective():
    text = lasso_sequence("F A & F B & G !C").describe()
    lines = text.splitlines()
    assert lines[1] == "lasso: (R1 R2)(R3)^omega (p=2, l=1)"
    assert lines[2:] == ["  prefix R1(Sigma={!C}, Gamma={A})",
                         "  prefix R2(Sigma={!C}, Gamma={B})",
                         "  suffix R3(Sigma={!C}, Gamma={})"]


def test_objective_is_frozen():
    o = lasso_sequence("F a").objectives[0]
    with pytest.raises(AttributeError):
        o.index = 3  # type: ignore[misc]

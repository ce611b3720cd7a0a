"""Barrier terms of ``shields.barriers``: Jacobians, metrics and curvature bounds."""

import zlib

import numpy as np
import pytest

from shields.barriers import (
    Arena,
    Connectivity,
    Disc,
    Ellipse,
    Halfplane,
    Negated,
    PairDistance,
)

N = 3  # robots in every test configuration
EPS = 1e-6


def make_terms():
    """Every term type, with non-trivial parameters (rotated ellipse, offset disc)."""
    return {
        "disc": Disc(1, [0.3, -0.2], 0.4),
        "ellipse": Ellipse(0, [0.1, 0.2], [0.5, 0.2], angle=0.7),
        "ellipse_neg_angle": Ellipse(2, [-0.3, 0.0], [0.15, 0.35], angle=-1.9),
        "connectivity": Connectivity(0, 2, delta1=0.4, delta2=0.05),
        "pair_distance": PairDistance.all_pairs(N, 0.15),
        "arena": Arena(N, [-1.6, 1.6, -1.0, 1.0]),
        "halfplane": Halfplane(1, [0.6, -1.3], 0.2),
    }


TERMS = make_terms()
ALL = {**TERMS, **{f"!{k}": Negated(v) for k, v in TERMS.items()}}
# Terms whose metric is smooth away from a measure-zero set (all of them).
IDS = sorted(ALL)


def random_points(rng, n=N):
    return rng.uniform(-1.2, 1.2, size=(n, 2))


def central_jacobian(fun, P, eps=EPS):
    h0 = fun(P)
    J = np.zeros((len(h0),) + P.shape)
    for i in range(P.shape[0]):
        for j in range(2):
            d = np.zeros_like(P)
            d[i, j] = eps
            J[:, i, j] = (fun(P + d) - fun(P - d)) / (2 * eps)
    return J


@pytest.mark.parametrize("name", IDS)
def test_barrier_jacobian_matches_finite_differences(name):
    term = ALL[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    for _ in range(20):
        P = random_points(rng)
        h, J = term.evaluate(P)
        assert h.shape == (term.k,) and J.shape == (term.k, N, 2)
        # (the two paths may round differently: 1 ulp at |h| ~ 89 is 1.4e-14 on a CPU
        # whose compiled code fuses a multiply-add the other path does not)
        np.testing.assert_allclose(term.value(P), h, rtol=4e-16, atol=1e-14)
        Jfd = central_jacobian(term.value, P)
        np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", IDS)
def test_barrier_metric_jacobian_matches_finite_differences(name):
    term = ALL[name]
    rng = np.random.default_rng(1 + zlib.crc32(name.encode()))
    for _ in range(20):
        P = random_points(rng)
        m, Jm = term.metric(P)
        assert m.shape == (term.k,) and Jm.shape == (term.k, N, 2)
        Jfd = central_jacobian(lambda Q: term.metric(Q)[0], P)
        np.testing.assert_allclose(Jm, Jfd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", IDS)
def test_barrier_metric_has_sign_of_h(name):
    term = ALL[name]
    rng = np.random.default_rng(2)
    seen = set()
    for _ in range(300):
        P = random_points(rng)
        h = term.value(P)
        m = term.metric(P)[0]
        np.testing.assert_array_equal(np.sign(m), np.sign(h))
        seen.update(np.sign(h).tolist())
    if not name.endswith("arena"):  # arena rows are positive on the sampled box
        assert seen >= {-1.0, 1.0}, "sampled both sides of the boundary"


def test_disc_metric_is_signed_distance():
    d = Disc(0, [0.2, 0.1], 0.3)
    P = np.array([[0.2 + 0.5, 0.1], [0.0, 0.0]])
    m, J = d.metric(P)
    assert m[0] == pytest.approx(0.3 - 0.5)
    np.testing.assert_allclose(J[0, 0], [-1.0, 0.0])
    np.testing.assert_allclose(J[0, 1], 0.0)


def test_ellipse_rotation_moves_the_long_axis():
    e = Ellipse(0, [0.0, 0.0], [0.5, 0.1], angle=np.pi / 2)
    on_y = np.array([[0.0, 0.45]])
    on_x = np.array([[0.45, 0.0]])
    assert e.value(on_y)[0] > 0 > e.value(on_x)[0]
    assert e.value(on_y)[0] == pytest.approx(1 - 0.45**2 / 0.25)


def test_connectivity_allowed_distance_shrinks_at_minus_delta1():
    c = Connectivity(0, 1, delta1=0.3, delta2=0.04)
    # Robot j at x = -delta1: allowed distance sqrt(delta2) = 0.2 m.
    P = np.array([[-0.3, 0.19], [-0.3, 0.0]])
    assert c.value(P)[0] > 0
    P[0, 1] = 0.21
    assert c.value(P)[0] < 0
    m = c.metric(P)[0][0]
    assert m == pytest.approx(0.2 - 0.21)


def max_neg_hessian_eig(fun, P, eps=1e-4):
    """Largest eigenvalue of -Hessian(fun) (scalar fun of the flattened P)."""
    x0 = P.reshape(-1)
    n = x0.size
    H = np.zeros((n, n))
    for a in range(n):
        for b in range(n):
            ea, eb = np.eye(n)[a] * eps, np.eye(n)[b] * eps
            f = lambda x: fun(x.reshape(P.shape))  # noqa: E731
            H[a, b] = (f(x0 + ea + eb) - f(x0 + ea - eb) - f(x0 - ea + eb) + f(x0 - ea - eb)) / (
                4 * eps**2
            )
    return np.linalg.eigvalsh(-H).max()


@pytest.mark.parametrize("name", IDS)
def test_barrier_curvature_bounds_second_order_drop(name):
    """h(P + D) >= h(P) + J.D - curvature/2 |D|^2 for random points and small steps."""
    term = ALL[name]
    rng = np.random.default_rng(3)
    for _ in range(200):
        P = random_points(rng)
        D = rng.normal(size=P.shape) * rng.choice([1e-3, 1e-2, 0.1])
        h, J = term.evaluate(P)
        lin = h + np.einsum("kij,ij->k", J, D)
        bound = lin - 0.5 * term.curvature * np.sum(D * D)
        assert np.all(term.value(P + D) >= bound - 1e-12)


CURVED = [n for n in IDS if ALL[n].curvature.max() > 0]
TIGHT = {"disc", "ellipse", "ellipse_neg_angle", "connectivity", "!pair_distance"}


@pytest.mark.parametrize("name", CURVED)
def test_barrier_curvature_bounds_largest_neg_hessian_eigenvalue(name):
    """``curvature`` bounds eig(-Hessian h) from above, and equals it where it is tight."""
    term = ALL[name]
    rng = np.random.default_rng(4)
    for _ in range(3):
        P = random_points(rng)
        for r in range(term.k):
            lam = max_neg_hessian_eig(lambda Q, r=r: term.value(Q)[r], P)
            assert lam <= term.curvature[r] + 1e-4
            if name in TIGHT:
                assert lam == pytest.approx(term.curvature[r], rel=1e-4)


def test_barrier_curvature_zero_only_for_convex_terms():
    assert set(CURVED) == {"disc", "ellipse", "ellipse_neg_angle", "connectivity",
                           "!connectivity", "!pair_distance"}


@pytest.mark.parametrize("name", sorted(TERMS))
def test_negated_flips_values_jacobians_and_curvatures(name):
    term = TERMS[name]
    neg = term.negated()
    assert isinstance(neg, Negated)
    assert neg.negated() is term
    P = random_points(np.random.default_rng(5))
    h, J = term.evaluate(P)
    hn, Jn = neg.evaluate(P)
    np.testing.assert_array_equal(hn, -h)
    np.testing.assert_array_equal(Jn, -J)
    np.testing.assert_array_equal(neg.curvature, term.neg_curvature)
    np.testing.assert_array_equal(neg.neg_curvature, term.curvature)
    np.testing.assert_array_equal(neg.bounded, term.neg_bounded)
    assert neg.names == tuple("!" + n for n in term.names)
    np.testing.assert_array_equal(neg.robots_per_row, term.robots_per_row)


def test_barrier_bounded_flags_follow_the_shapes():
    assert Disc(0, [0, 0], 1).bounded.tolist() == [True]
    assert Disc(0, [0, 0], 1).negated().bounded.tolist() == [False]
    assert Ellipse(0, [0, 0], [1, 2]).bounded.tolist() == [True]
    assert Connectivity(0, 1, 0.1, 0.1).bounded.tolist() == [False]
    assert PairDistance.all_pairs(3, 0.1).negated().bounded.tolist() == [True] * 3


def test_arena_rows_are_walls_in_order():
    a = Arena(2, [-1.0, 2.0, -0.5, 0.5], robot_names=["a", "b"])
    P = np.array([[0.0, 0.1], [1.5, -0.4]])
    np.testing.assert_allclose(a.value(P), [1.0, 2.0, 0.6, 0.4, 2.5, 0.5, 0.1, 0.9])
    assert a.names[:4] == ("wall_xmin(a)", "wall_xmax(a)", "wall_ymin(a)", "wall_ymax(a)")
    assert a.names[4] == "wall_xmin(b)"


def test_pair_distance_all_pairs_names_and_values():
    pd = PairDistance.all_pairs(3, 0.1, robot_names=["r1", "r2", "r3"])
    assert pd.names == ("dist(r1,r2)", "dist(r1,r3)", "dist(r2,r3)")
    P = np.array([[0.0, 0.0], [0.3, 0.4], [0.0, 0.05]])
    np.testing.assert_allclose(pd.value(P), [0.25 - 0.01, 0.0025 - 0.01, 0.09 + 0.1225 - 0.01])


def test_disc_bad_radius_raises():
    with pytest.raises(ValueError, match="disc radius must be > 0 m, got -0.1"):
        Disc(0, [0, 0], -0.1)


def test_ellipse_bad_axes_raises():
    with pytest.raises(ValueError, match="ellipse axes must both be > 0 m"):
        Ellipse(0, [0, 0], [0.2, 0.0])


def test_connectivity_bad_parameters_raise():
    with pytest.raises(ValueError, match="two different robots"):
        Connectivity(1, 1, 0.1, 0.1)
    with pytest.raises(ValueError, match="delta2 must be > 0"):
        Connectivity(0, 1, 0.1, 0.0)


def test_arena_bad_bounds_raise():
    with pytest.raises(ValueError, match="min < max"):
        Arena(1, [1.0, -1.0, -1.0, 1.0])

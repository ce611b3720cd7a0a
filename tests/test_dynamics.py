"""Robot models of ``shields.dynamics``: exact point motion, heading, input limits."""

import math

import numpy as np
import pytest

from shields.dynamics import SingleIntegrator, Unicycle, make_dynamics

DT = 0.033


def random_states(rng, n, unicycle=True):
    p = rng.uniform(-1.0, 1.0, size=(n, 2))
    if not unicycle:
        return p
    return np.column_stack([p, rng.uniform(-math.pi, math.pi, size=n)])


def wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def test_single_integrator_step_is_euler():
    dyn = SingleIntegrator(max_speed=0.2)
    rng = np.random.default_rng(0)
    x = random_states(rng, 4, unicycle=False)
    u = rng.normal(size=(4, 2)) * 0.1
    np.testing.assert_allclose(dyn.step(x, u, DT), x + u * DT, rtol=0, atol=1e-15)
    np.testing.assert_allclose(dyn.point(x), x)


@pytest.mark.parametrize("dt", [0.001, 0.033, 0.5])
def test_unicycle_step_moves_point_exactly(dt):
    dyn = Unicycle(max_speed=0.2, projection_distance=0.05)
    rng = np.random.default_rng(1)
    x = random_states(rng, 50)
    u = rng.normal(size=(50, 2)) * 0.15
    x1 = dyn.step(x, u, dt)
    np.testing.assert_allclose(dyn.point(x1), dyn.point(x) + u * dt, rtol=0, atol=1e-12)
    assert np.all(np.abs(x1[:, 2]) <= math.pi)


def test_unicycle_step_zero_input_keeps_state():
    dyn = Unicycle()
    rng = np.random.default_rng(2)
    x = random_states(rng, 5)
    x1 = dyn.step(x, np.zeros((5, 2)), DT)
    np.testing.assert_allclose(x1, x, atol=1e-15)


def test_unicycle_step_heading_matches_integrated_si_to_uni():
    """The closed-form heading equals a fine RK4 integration of the unicycle under the
    continuously re-evaluated si_to_uni map with ``u`` held."""
    dyn = Unicycle(projection_distance=0.05)
    rng = np.random.default_rng(3)
    x0 = random_states(rng, 6)
    u = rng.normal(size=(6, 2)) * 0.15
    dt = 0.1

    def rhs(x):
        vw = dyn.native_inputs(x, u)
        return np.column_stack(
            [vw[:, 0] * np.cos(x[:, 2]), vw[:, 0] * np.sin(x[:, 2]), vw[:, 1]]
        )

    x = x0.copy()
    n_sub = 2000
    h = dt / n_sub
    for _ in range(n_sub):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * h * k1)
        k3 = rhs(x + 0.5 * h * k2)
        k4 = rhs(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    x1 = dyn.step(x0, u, dt)
    np.testing.assert_allclose(x1[:, :2], x[:, :2], atol=1e-9)
    np.testing.assert_allclose(wrap(x1[:, 2] - x[:, 2]), 0.0, atol=1e-9)


def test_unicycle_heading_converges_to_input_direction():
    dyn = Unicycle(projection_distance=0.05)
    rng = np.random.default_rng(4)
    x = random_states(rng, 20)
    u = rng.normal(size=(20, 2))
    u = 0.15 * u / np.linalg.norm(u, axis=1, keepdims=True)
    phi = np.arctan2(u[:, 1], u[:, 0])
    # Start away from the unstable equilibrium psi = pi (driving backwards).
    x[:, 2] = wrap(phi + rng.choice([-1, 1], size=20) * rng.uniform(0.1, 2.5, size=20))
    err = [np.abs(wrap(x[:, 2] - phi))]
    for _ in range(150):
        x = dyn.step(x, u, DT)
        err.append(np.abs(wrap(x[:, 2] - phi)))
    err = np.array(err)
    assert np.all(np.diff(err, axis=0) <= 1e-12), "heading error must not grow"
    assert np.all(err[-1] < 1e-3)
    assert np.all(err[0] > 1e-2)
    # The closed form: tan(psi/2) decays like exp(-|u| t / l).
    t = np.arange(len(err))[:, None] * DT
    expected = 2 * np.arctan(np.tan(err[0] / 2) * np.exp(-0.15 * t / 0.05))
    np.testing.assert_allclose(err, expected, rtol=1e-9, atol=1e-13)


def test_unicycle_step_backwards_equilibrium_stays():
    dyn = Unicycle()
    x = np.array([[0.0, 0.0, 0.0]])
    u = np.array([[-0.1, 0.0]])  # straight behind the heading: psi = pi
    x1 = dyn.step(x, u, DT)
    assert x1[0, 2] == 0.0  # the heading stays; the robot backs up
    np.testing.assert_allclose(dyn.point(x1), dyn.point(x) + u * DT, atol=1e-15)


def test_unicycle_step_angular_speed_decreases_when_heading_within_90_deg():
    """``omega = -(|u|/l) sin(psi)`` with ``|psi|`` decaying: ``|omega|`` falls while
    ``|psi| <= pi/2`` and can rise (up to ``|u|/l``) when the robot starts facing away."""
    dyn = Unicycle(projection_distance=0.05)
    rng = np.random.default_rng(5)
    n = 200
    x = random_states(rng, n)
    u = rng.normal(size=(n, 2)) * 0.15
    phi = np.arctan2(u[:, 1], u[:, 0])
    psi = wrap(x[:, 2] - phi)
    w0 = np.abs(dyn.native_inputs(x, u)[:, 1])
    w1 = np.abs(dyn.native_inputs(dyn.step(x, u, DT), u)[:, 1])
    ahead = np.abs(psi) <= math.pi / 2
    assert np.all(w1[ahead] <= w0[ahead] + 1e-12)
    assert np.any(w1[ahead] < w0[ahead] - 1e-3)
    assert np.any(w1[~ahead] > w0[~ahead] + 1e-3)


def test_unicycle_native_inputs_match_si_to_uni():
    l = 0.07
    dyn = Unicycle(projection_distance=l)
    rng = np.random.default_rng(6)
    x = random_states(rng, 25)
    u = rng.normal(size=(25, 2))
    vw = dyn.native_inputs(x, u)
    th = x[:, 2]
    # Robotarium si_to_uni_dyn: v = cos u_x + sin u_y, w = (-sin u_x + cos u_y) / l.
    for k in range(25):
        v = math.cos(th[k]) * u[k, 0] + math.sin(th[k]) * u[k, 1]
        w = (-math.sin(th[k]) * u[k, 0] + math.cos(th[k]) * u[k, 1]) / l
        assert vw[k, 0] == pytest.approx(v, abs=1e-14)
        assert vw[k, 1] == pytest.approx(w, abs=1e-12)
    # The look-ahead point then moves with p_dot = R(theta) diag(1, l) (v, w) = u.
    pdot = np.column_stack(
        [
            vw[:, 0] * np.cos(th) - l * vw[:, 1] * np.sin(th),
            vw[:, 0] * np.sin(th) + l * vw[:, 1] * np.cos(th),
        ]
    )
    np.testing.assert_allclose(pdot, u, atol=1e-12)


def test_unicycle_g_maps_native_inputs_to_base_velocity():
    dyn = Unicycle()
    x = np.array([0.3, -0.2, 0.7])
    g = dyn.g(x)
    assert g.shape == (3, 2)
    np.testing.assert_allclose(g @ [1.0, 0.0], [math.cos(0.7), math.sin(0.7), 0.0])
    np.testing.assert_allclose(g @ [0.0, 1.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(dyn.f(x), 0.0)


def test_unicycle_state_from_point_roundtrips():
    dyn = Unicycle(projection_distance=0.05)
    rng = np.random.default_rng(7)
    p = rng.uniform(-1, 1, size=(5, 2))
    th = rng.uniform(-3, 3, size=5)
    x = dyn.state_from_point(p, th)
    np.testing.assert_allclose(dyn.point(x), p, atol=1e-15)
    np.testing.assert_allclose(x[:, 2], th)


@pytest.mark.parametrize("kind", ["single_integrator", "unicycle"])
def test_saturate_lands_inside_limit_rows_and_keeps_direction(kind):
    dyn = make_dynamics(kind, max_speed=0.2)
    rng = np.random.default_rng(8)
    n = 200
    x = random_states(rng, n, unicycle=kind == "unicycle")
    u = rng.normal(size=(n, 2)) * rng.choice([0.01, 0.3, 5.0], size=(n, 1))
    us = dyn.saturate(x, u)
    A, b = dyn.limit_rows(x)
    slack = b - np.einsum("nkj,nj->nk", A, us)
    assert np.all(slack >= -1e-12)
    # Same direction: parallel and not reversed, never longer.
    cross = u[:, 0] * us[:, 1] - u[:, 1] * us[:, 0]
    np.testing.assert_allclose(cross, 0.0, atol=1e-12)
    assert np.all(np.einsum("nj,nj->n", u, us) >= 0)
    assert np.all(np.linalg.norm(us, axis=1) <= np.linalg.norm(u, axis=1) + 1e-15)
    # Inputs inside are untouched; inputs outside end on the boundary (a row is active).
    inside = np.all(np.einsum("nkj,nj->nk", A, u) <= b, axis=1)
    np.testing.assert_array_equal(us[inside], u[inside])
    assert (~inside).sum() > 50
    np.testing.assert_allclose(slack[~inside].min(axis=1), 0.0, atol=1e-12)


def test_limit_rows_first_four_are_axis_bounds():
    dyn = Unicycle(max_speed=0.2)
    x = np.array([[0.0, 0.0, 0.4], [0.1, 0.2, -2.0]])
    A, b = dyn.limit_rows(x)
    assert A.shape == (2, 10, 2) and b.shape == (2, 10)
    axes = np.broadcast_to([[1, 0], [-1, 0], [0, 1], [0, -1]], (2, 4, 2))
    np.testing.assert_array_equal(A[:, :4], axes)


@pytest.mark.parametrize("kind", ["single_integrator", "unicycle"])
def test_limit_rows_bound_speed_and_angular_speed(kind):
    vmax, wmax = 0.2, 3.6
    dyn = make_dynamics(kind, max_speed=vmax, max_angular_speed=wmax)
    rng = np.random.default_rng(9)
    n = 2000
    x = random_states(rng, n, unicycle=kind == "unicycle")
    # Points on the boundary of the polytope in every direction: the worst case.
    ang = rng.uniform(-math.pi, math.pi, size=n)
    u = dyn.saturate(x, 10.0 * np.column_stack([np.cos(ang), np.sin(ang)]))
    speed = np.linalg.norm(u, axis=1)
    assert np.all(speed <= vmax * (1 + 1e-12))
    if kind == "unicycle":
        w = dyn.native_inputs(x, u)[:, 1]
        assert np.all(np.abs(w) <= wmax * (1 + 1e-12))
        assert np.abs(w).max() > 0.99 * wmax  # the omega rows are active somewhere
    else:
        # The inscribed octagon reaches at least cos(pi/8) v_max in every direction.
        assert speed.min() >= vmax * math.cos(math.pi / 8) - 1e-12
        assert speed.max() > 0.999 * vmax


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf")])
def test_dynamics_bad_max_speed_raises(bad):
    with pytest.raises(ValueError, match="max_speed must be a positive number"):
        SingleIntegrator(max_speed=bad)
    with pytest.raises(ValueError, match="max_speed must be a positive number"):
        Unicycle(max_speed=bad)


@pytest.mark.parametrize("bad", [0.0, -0.05])
def test_unicycle_bad_projection_distance_raises(bad):
    with pytest.raises(ValueError, match="projection_distance must be > 0"):
        Unicycle(projection_distance=bad)


def test_unicycle_bad_max_angular_speed_raises():
    with pytest.raises(ValueError, match="max_angular_speed must be > 0"):
        Unicycle(max_angular_speed=0.0)


def test_make_dynamics_unknown_kind_raises():
    msg = "unknown dynamics 'car'.*'single_integrator', 'unicycle'"
    with pytest.raises(ValueError, match=msg):
        make_dynamics("car")


def test_make_dynamics_passes_parameters():
    dyn = make_dynamics("unicycle", max_speed=0.3, projection_distance=0.08, max_angular_speed=2.0)
    assert isinstance(dyn, Unicycle)
    assert (dyn.max_speed, dyn.projection_distance, dyn.max_angular_speed) == (0.3, 0.08, 2.0)
    assert dyn.state_dim == 3 and dyn.name == "unicycle"
    si = make_dynamics("single_integrator", max_speed=0.5)
    assert isinstance(si, SingleIntegrator) and si.state_dim == 2 and si.max_speed == 0.5


@pytest.mark.parametrize("n", [3, 12])
def test_advance_returns_the_step_and_its_points(n):
    dyn = Unicycle()
    rng = np.random.default_rng(40 + n)
    x = random_states(rng, n)
    u = rng.normal(size=(n, 2)) * 0.15
    x1, P1 = dyn.advance(x, u, DT)
    np.testing.assert_allclose(x1, dyn.step(x, u, DT), atol=1e-15)
    np.testing.assert_allclose(P1, dyn.point(x1), atol=1e-12)
    np.testing.assert_allclose(P1, dyn.point(x) + u * DT, atol=1e-12)

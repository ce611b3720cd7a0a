"""The region-shape registry (cbf_envs.shapes): one class per shape, no shape switch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from cbf_envs.bounds import BOUNDS, Bound
from cbf_envs.scenario import ScenarioError, load_scenario, scenario_from_dict
from cbf_envs.schema import num, vec
from cbf_envs.shapes import SHAPES, Shape, available_shapes, register_shape
from shields import barriers


def base_dict(region: dict) -> dict:
    return {
        "name": "t", "dt": 0.033, "spec": "F r1.A", "arena": [-1.6, 1.6, -1.0, 1.0],
        "robots": [{"name": "r1", "start": [-1.0, 0.0]}], "regions": {"A": region},
    }


@dataclass(frozen=True)
class Round(Shape):
    """A toy shape registered by the test: a disc given by its diameter."""

    center: tuple[float, float]
    diameter: float

    kind = "round_test"
    keys = ("diameter",)
    bounds = {"diameter": Bound(1e-3, 10.0, "m", "round_test diameter")}

    @classmethod
    def parse(cls, table, where):
        return cls(vec(table, "center", where, 2), num(table, "diameter", where, positive=True))

    def barrier(self, robot, name):
        return barriers.Disc(robot, self.center, self.diameter / 2, name=name)

    def half_extent(self):
        return (self.diameter / 2,) * 2

    def patch(self, **kw):
        from matplotlib.patches import Circle

        return Circle(self.center, self.diameter / 2, **kw)

    def table(self):
        return {"diameter": self.diameter}


@pytest.fixture
def round_shape():
    register_shape(Round)
    yield Round
    SHAPES.pop("round_test")
    BOUNDS.pop("diameter")


def test_shapes_builtin_are_registered_classes():
    assert {"disc", "ellipse"} <= set(available_shapes())
    sc = load_scenario("surveillance")
    for reg in sc.regions.values():
        assert isinstance(reg.geometry, SHAPES[reg.shape])
        assert reg.geometry.to_table() == sc.to_dict()["regions"][reg.name]


def test_shapes_a_registered_shape_loads_checks_bounds_and_draws(round_shape):
    sc = scenario_from_dict(base_dict({"shape": "round_test", "center": [0.5, 0.0],
                                       "diameter": 0.4}))
    reg = sc.regions["A"]
    assert reg.shape == "round_test" and reg.diameter == 0.4
    assert reg.contains((0.6, 0.0)) and not reg.contains((0.8, 0.0))
    assert sc.to_dict()["regions"]["A"] == {"shape": "round_test", "center": [0.5, 0.0],
                                           "diameter": 0.4}
    with pytest.raises(ScenarioError, match=r"'diameter' = 20 is out of bounds: it must be in "
                                            r"\[0.001, 10\] m"):
        scenario_from_dict(base_dict({"shape": "round_test", "center": [0.5, 0.0],
                                      "diameter": 20}))
    with pytest.raises(ScenarioError, match=r"unknown key\(s\) \['radius'\] for a round_test"):
        scenario_from_dict(base_dict({"shape": "round_test", "center": [0.5, 0.0],
                                      "diameter": 0.4, "radius": 1}))
    from cbf_envs.render import Renderer
    from cbf_envs.task import Task

    r = Renderer(sc, size=(160, 120))
    img = r.frame(sc.initial_state(), [], 0, Task(sc))
    r.close()
    assert img.shape == (120, 160, 3) and (img != 255).any()


def test_shapes_unknown_shape_names_the_registered_ones():
    with pytest.raises(ScenarioError, match=r"unknown shape 'blob'; use one of 'disc', 'ellipse'"):
        scenario_from_dict(base_dict({"shape": "blob", "center": [0.5, 0.0]}))


def test_shapes_register_refuses_a_taken_name_or_a_contradicting_bound(round_shape):
    @dataclass(frozen=True)
    class Other(Round):
        kind = "round_test"

    with pytest.raises(ValueError, match="already registered"):
        register_shape(Other)

    @dataclass(frozen=True)
    class Clash(Round):
        kind = "clash_test"
        bounds = {"radius": Bound(0.0, 1.0, "m", "other")}

    with pytest.raises(ValueError, match="contradicts"):
        register_shape(Clash)
    with pytest.raises(ValueError, match="Shape subclass"):
        register_shape(dict)


def test_shapes_mixed_rowset_values_metric_matches_the_numpy_reference():
    """Quadratic rows and rows on a shape's own kernel in one set (Task.world's path)."""
    from cbf_envs.shapes.rectangle import RoundedRectangle
    from shields.barriers import Connectivity, Disc, Ellipse, PairDistance
    from shields.fast import RowSet

    rng = np.random.default_rng(3)
    bars = [RoundedRectangle(0, (0.2, 0.1), (0.5, 0.3), 0.3, 0.05), Disc(1, (0.0, 0.5), 0.2),
            RoundedRectangle(2, (-0.4, 0.0), (0.3, 0.6), -0.2, 0.1).negated(),
            Ellipse(2, (0.5, -0.5), (0.3, 0.1), 0.4), Connectivity(0, 1, 0.5, 0.05),
            PairDistance.all_pairs(3, 0.15)]
    fast = RowSet(bars)
    assert fast.compiled and fast.kp == 2 and fast.kq == 6
    for _ in range(50):
        P = rng.uniform(-1, 1, (3, 2))
        h2 = np.concatenate([b.evaluate(P)[0] for b in bars])
        m2 = np.concatenate([b.metric(P)[0] for b in bars])
        for k in (5, fast.k):
            m1, h1 = fast.values_metric(P, k)
            np.testing.assert_allclose(h1, h2, atol=1e-12)
            np.testing.assert_allclose(m1, m2[:k], atol=1e-12)
            np.testing.assert_allclose(fast.values(P), h2, atol=1e-12)

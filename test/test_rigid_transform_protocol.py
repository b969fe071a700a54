"""SE2 and SE3 (and their batches) share one protocol: compose, inverse, exp, log, adjoint,
plus / minus with the right perturbation, equality, and the same argument checks."""

from __future__ import annotations

import numpy as np
import pytest

from orasis_uncertainty.errors import DimensionError
from orasis_uncertainty.geometry.se2 import SE2, SE2Batch
from orasis_uncertainty.geometry.se3 import SE3, SE3Batch
from orasis_uncertainty.geometry.transform import RigidTransform
from orasis_uncertainty.uncertainty import propagation as prop
from orasis_uncertainty.uncertainty.uncertain_transform import (
    UncertainTransform,
    UncertainTransformBatch,
)

RNG = np.random.default_rng(11)


def _se2() -> SE2:
    return SE2.exp(RNG.normal(size=3) * [2.0, 2.0, 1.5])


def _se3() -> SE3:
    return SE3.exp(RNG.normal(size=6) * [2.0, 2.0, 2.0, 0.8, 0.8, 0.8])


@pytest.mark.parametrize("make", [_se2, _se3], ids=["SE2", "SE3"])
def test_plus_is_compose_with_exp_and_minus_is_log_of_the_relative_pose(make):
    t0, t1 = make(), make()
    xi = t1.minus(t0)
    np.testing.assert_allclose(xi, t0.between(t1).log(), atol=0)
    assert t0.plus(xi).is_close(t1, atol=1e-12)
    assert t0.plus(xi).is_close(t0 @ type(t0).exp(xi), atol=0)
    np.testing.assert_allclose(t0.minus(t0), np.zeros(t0.dof), atol=1e-15)


@pytest.mark.parametrize(
    ("single", "batch"), [(SE2, SE2Batch), (SE3, SE3Batch)], ids=["SE2", "SE3"]
)
def test_batches_plus_and_minus_element_wise(single, batch):
    dof = single.dof
    xi0 = RNG.normal(size=(5, dof)) * 0.7
    xi1 = RNG.normal(size=(5, dof)) * 0.7
    b0, b1 = batch.exp(xi0), batch.exp(xi1)
    d = b1.minus(b0)
    for i in range(5):
        np.testing.assert_allclose(d[i], b1[i].minus(b0[i]), atol=1e-12)
    assert b0.plus(d).is_close(b1, atol=1e-12)


def test_every_transform_is_a_rigid_transform_of_its_group():
    for t, group in ((_se2(), "SE2"), (SE2Batch.identity(2), "SE2")):
        assert isinstance(t, RigidTransform) and t.group == group and t.dof == 3
    for t in (_se3(), SE3Batch.identity(2)):
        assert isinstance(t, RigidTransform) and t.group == "SE3" and t.dof == 6


def test_equality_and_hash_are_by_value_on_both_groups():
    a = _se3()
    same = SE3.unchecked(a.rotation.copy(), a.translation.copy())
    assert a == same and hash(a) == hash(same) and len({a, same}) == 1
    assert a != a.plus(np.full(6, 1e-9))
    b = _se2()
    assert b == SE2(b.x, b.y, b.theta) and hash(b) == hash(SE2(b.x, b.y, b.theta))
    assert a != b


@pytest.mark.parametrize(
    ("t", "other"),
    [
        (SE2(1.0, 2.0, 0.3), SE3()),
        (SE3(), SE2(1.0, 2.0, 0.3)),
        (SE2Batch.identity(2), SE3Batch.identity(2)),
        (SE3Batch.identity(2), SE2Batch.identity(2)),
    ],
)
@pytest.mark.parametrize("op", ["compose", "between", "minus"])
def test_an_operand_of_the_other_group_is_a_dimension_error(t, other, op):
    with pytest.raises(DimensionError, match="other must be an SE"):
        getattr(t, op)(other)


@pytest.mark.parametrize("t", [SE2(1.0, 2.0, 0.3), SE3()])
def test_an_operand_that_is_no_transform_is_a_value_error_naming_it(t):
    with pytest.raises(ValueError, match=r"other must be an SE.*got str") as info:
        t.compose("base_link")
    assert not isinstance(info.value, DimensionError)


@pytest.mark.parametrize(("cls", "wrong"), [(SE2, 6), (SE3, 3), (SE2Batch, 6), (SE3Batch, 3)])
def test_a_tangent_of_the_wrong_size_is_a_dimension_error(cls, wrong):
    shape = (wrong,) if cls in (SE2, SE3) else (4, wrong)
    with pytest.raises(DimensionError, match="xi: expected shape"):
        cls.exp(np.zeros(shape))
    with pytest.raises(DimensionError):
        cls.exp(np.zeros((*shape[:-1], cls.dof))).plus(np.zeros(shape))


def test_method_names_are_the_typed_literal_and_plain_strings_still_work():
    assert set(prop.METHODS) == {
        "default",
        "first_order",
        "second_order",
        "fourth_order",
        "sigma_point",
        "monte_carlo",
        "cubature",
        "precise",
    }
    assert prop.check_method("cubature") == "cubature"
    with pytest.raises(ValueError, match="unknown propagation method 'cubic'"):
        prop.check_method("cubic")


def test_matmul_is_compound_with_the_default_method_for_singles_and_batches():
    a = UncertainTransform(_se2(), np.diag([0.1, 0.2, 0.05]))
    b = UncertainTransform(_se2(), np.diag([0.3, 0.1, 0.02]))
    np.testing.assert_array_equal((a @ b).cov, a.compound(b, "default").cov)
    ba = UncertainTransformBatch.from_list([a, b])
    bb = UncertainTransformBatch.from_list([b, a])
    np.testing.assert_array_equal((ba @ bb).covs, ba.compound(bb, "default").covs)
    np.testing.assert_array_equal((ba @ bb).covs, ba.compound(bb, "first_order").covs)
    with pytest.raises(ValueError, match="first_order' only"):
        ba.compound(bb, "cubature")

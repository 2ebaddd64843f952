"""Tests of robot_model: Table 1 / Fig. 7 numbers, rigid-body identities, bounds, file validation.

Axis indices are 0-based: the paper's axis 2 (Table 1) is index 1.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from robot_model import JointDrive, RobotModel, RobotModelError
from robot_model.yaml_loader import load_yaml

N_RANDOM = 50


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.default()


@pytest.fixture(scope="module")
def configs(model) -> np.ndarray:
    rng = np.random.default_rng(7)
    lo, hi = model.position_limits_rad
    return rng.uniform(lo, hi, size=(N_RANDOM, model.n_joints))


def _data_dir() -> Path:
    return Path(str(importlib.resources.files("robot_model") / "data"))


# ---- the shipped robot -------------------------------------------------------------
def test_default_robot_is_lwr7_with_seven_revolute_joints(model):
    assert model.n_joints == 7
    assert model.joint_names == ("a1", "a2", "a3", "a4", "a5", "a6", "a7")
    assert len(model.drives) == 7 and all(isinstance(d, JointDrive) for d in model.drives)


def test_package_data_is_readable_through_importlib_resources():
    data = importlib.resources.files("robot_model") / "data"
    assert "<robot" in (data / "lwr7.urdf").read_text()
    assert "joints" in load_yaml((data / "lwr7_drives.yaml").read_text())


def test_axis2_drive_is_table1_exactly(model):
    d = model.drives[1]
    assert d.motor_inertia_kgm2 == 4.44
    assert d.stiffness_nm_per_rad == 1.4e4
    assert d.damping_nms_per_rad == 0.1075
    assert d.viscous_friction_nms_per_rad == 41.995


def test_table1_m22_max_within_3_percent(model):
    m22_max = model.inertia_range(1)[1]
    assert m22_max == pytest.approx(10.277, rel=0.03)
    assert m22_max == pytest.approx(10.277, rel=1e-3)  # what the design achieves (exact solve)


def test_table1_g2_max_within_3_percent(model):
    g2_max = model.gravity_max(1)
    assert g2_max == pytest.approx(105.1, rel=0.03)
    assert g2_max == pytest.approx(105.1, rel=1e-3)


def test_table1_maxima_are_at_the_straight_horizontal_arm(model):
    q = np.zeros(7)
    q[1] = np.pi / 2
    assert abs(model.gravity(q)[1]) == pytest.approx(model.gravity_max(1), rel=1e-6)
    assert model.mass_matrix(np.zeros(7))[1, 1] == pytest.approx(model.inertia_range(1)[1], rel=1e-6)


def test_fig7_m11_from_0p1_vertical_to_10p3_horizontal(model):
    q = np.zeros(7)
    m11_vertical = model.mass_matrix(q)[0, 0]
    q[1] = np.pi / 2
    m11_horizontal = model.mass_matrix(q)[0, 0]
    assert m11_vertical == pytest.approx(0.1, rel=0.05)
    assert m11_horizontal == pytest.approx(10.3, rel=0.03)
    lo, hi = model.inertia_range(0)
    assert lo == pytest.approx(0.1, rel=0.05) and hi == pytest.approx(10.3, rel=0.03)


def test_alpha_is_below_every_joint_stiffness(model):
    # eq. (27) needs alpha < k_i; a model breaking it could never be stabilized by (6).
    assert model.gravity_gradient_bound() < model.drive_vector("stiffness_nm_per_rad").min()


def test_fastest_joint_mode_is_below_150_hz(model):
    omega = model.fastest_joint_mode_rad_per_s()
    assert omega < 2 * np.pi * 150
    k = model.drive_vector("stiffness_nm_per_rad")
    j = model.drive_vector("motor_inertia_kgm2")
    per_joint = [np.sqrt(k[i] * (1 / j[i] + 1 / model.inertia_range(i)[0])) for i in range(7)]
    assert omega >= max(per_joint)


# ---- rigid-body identities ------------------------------------------------------------
def test_mass_matrix_is_symmetric_positive_definite(model, configs):
    for q in configs:
        m = model.mass_matrix(q)
        assert np.array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 1e-3


def test_gravity_is_gradient_of_potential_energy(model, configs):
    # eq. (10): dU_G/dq = g
    h = 1e-6
    for q in configs[:20]:
        grad = np.array(
            [(model.potential_energy(q + h * e) - model.potential_energy(q - h * e)) / (2 * h) for e in np.eye(7)]
        )
        np.testing.assert_allclose(model.gravity(q), grad, atol=1e-5 * 105.1)


def test_gravity_jacobian_matches_finite_differences(model, configs):
    h = 1e-6
    for q in configs[:20]:
        fd = np.column_stack([(model.gravity(q + h * e) - model.gravity(q - h * e)) / (2 * h) for e in np.eye(7)])
        np.testing.assert_allclose(model.gravity_jacobian(q), fd, atol=1e-4)


def test_forward_dynamics_inverts_the_link_equation(model, configs):
    # eq. (2): M q_dd + C v + g = tau
    rng = np.random.default_rng(3)
    for q in configs[:20]:
        v = rng.normal(size=7)
        tau = rng.normal(scale=20.0, size=7)
        a = model.forward_dynamics(q, v, tau)
        lhs = model.mass_matrix(q) @ a + model.coriolis_times_velocity(q, v) + model.gravity(q)
        np.testing.assert_allclose(lhs, tau, atol=1e-8)
        assert model.kinetic_energy(q, v) == pytest.approx(0.5 * v @ model.mass_matrix(q) @ v, rel=1e-10)


def test_coriolis_satisfies_skew_symmetry_p2(model, configs):
    # (P2): v^T (1/2 M_dot - C) v = 0, i.e. v^T C v = 1/2 v^T M_dot v, M_dot by finite differences.
    rng = np.random.default_rng(4)
    h = 1e-7
    for q in configs[:10]:
        v = rng.normal(size=7)
        m_dot = (model.mass_matrix(q + h * v) - model.mass_matrix(q - h * v)) / (2 * h)
        assert v @ model.coriolis_times_velocity(q, v) == pytest.approx(0.5 * v @ m_dot @ v, abs=1e-5)


def test_mii_does_not_depend_on_q1_to_qi(model, configs):
    # eq. (5): m_ii depends on q_{i+1..N} only
    rng = np.random.default_rng(5)
    for q in configs[:10]:
        for i in range(7):
            q_other = q.copy()
            q_other[: i + 1] = rng.uniform(-np.pi, np.pi, size=i + 1)
            assert model.mass_matrix(q_other)[i, i] == pytest.approx(model.mass_matrix(q)[i, i], rel=1e-12, abs=1e-14)


def test_gravity_gradient_bound_dominates_sampled_spectral_norms(model):
    alpha = model.gravity_gradient_bound()
    rng = np.random.default_rng(11)  # not the seed the bound was computed with
    worst = max(np.linalg.norm(model.gravity_jacobian(q), 2) for q in rng.uniform(-np.pi, np.pi, size=(3000, 7)))
    assert worst <= alpha
    assert worst >= alpha / 1.5  # and not absurdly loose
    # eq. (12) directly on random pairs
    for _ in range(200):
        a, b = rng.uniform(-np.pi, np.pi, size=(2, 7))
        assert np.linalg.norm(model.gravity(a) - model.gravity(b)) <= alpha * np.linalg.norm(a - b)


def test_inertia_range_brackets_samples_and_is_cached(model, configs):
    for i in range(7):
        lo, hi = model.inertia_range(i)
        diag = [model.mass_matrix(q)[i, i] for q in configs]
        assert lo <= min(diag) + 1e-12 and max(diag) <= hi + 1e-12
    assert model.inertia_range(1) is model.inertia_range(1)


def test_gravity_of_vertical_axis_is_zero(model, configs):
    assert model.gravity_max(0) < 1e-9
    assert all(abs(model.gravity(q)[0]) < 1e-9 for q in configs)


# ---- argument validation ----------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.zeros(6), np.zeros((7, 1)), [0.0] * 6 + [np.nan], "abc"])
def test_bad_configuration_raises_robot_model_error(model, bad):
    with pytest.raises(RobotModelError, match=r"q must"):
        model.gravity(bad)
    assert issubclass(RobotModelError, ValueError)


@pytest.mark.parametrize("axis", [-1, 7, 1.0, True])
def test_bad_axis_index_is_refused(model, axis):
    with pytest.raises(RobotModelError, match=r"0-based joint index in \[0, 6\]"):
        model.inertia_range(axis)


# ---- from_files validation --------------------------------------------------------------
def _write_drives(tmp_path: Path, mutate) -> Path:
    doc = load_yaml((_data_dir() / "lwr7_drives.yaml").read_text())
    mutate(doc)
    path = tmp_path / "drives.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_from_files_loads_the_shipped_files(tmp_path):
    path = _write_drives(tmp_path, lambda doc: None)
    m = RobotModel.from_files(_data_dir() / "lwr7.urdf", path)
    assert m.drives == RobotModel.default().drives


def test_from_files_missing_field_names_file_joint_and_field(tmp_path):
    path = _write_drives(tmp_path, lambda doc: doc["joints"][3].pop("damping_nms_per_rad"))
    with pytest.raises(RobotModelError) as err:
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)
    msg = str(err.value)
    assert str(path) in msg and "'a4'" in msg and "damping_nms_per_rad" in msg and "missing" in msg


def test_from_files_negative_stiffness_names_field_and_range(tmp_path):
    path = _write_drives(tmp_path, lambda doc: doc["joints"][1].__setitem__("stiffness_nm_per_rad", -14000.0))
    with pytest.raises(RobotModelError) as err:
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)
    msg = str(err.value)
    assert "'a2'" in msg and "stiffness_nm_per_rad" in msg and "-14000.0" in msg and "in [1, 1e+08] N m/rad" in msg


def test_from_files_wrong_joint_count(tmp_path):
    path = _write_drives(tmp_path, lambda doc: doc["joints"].pop())
    with pytest.raises(RobotModelError, match=r"lists 6 joint\(s\) but the URDF has 7"):
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)


def test_from_files_wrong_joint_name(tmp_path):
    path = _write_drives(tmp_path, lambda doc: doc["joints"][2].__setitem__("name", "elbow"))
    with pytest.raises(RobotModelError, match=r"joints\[2\] is named 'elbow' but URDF joint 2 is 'a3'"):
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)


@pytest.mark.parametrize(
    "field, value, accepted",
    [
        ("torque_dependent_friction", 1.5, "in [0, 1)"),
        ("motor_inertia_kgm2", float("nan"), "in [1e-06, 10000] kg m^2"),
        ("position_limits_rad", [1.0, -1.0], "lower < upper"),
        ("torque_sensor_lsb_nm", "fine", "not a number"),
    ],
)
def test_from_files_out_of_range_values(tmp_path, field, value, accepted):
    path = _write_drives(tmp_path, lambda doc: doc["joints"][6].__setitem__(field, value))
    with pytest.raises(RobotModelError) as err:
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)
    assert "'a7'" in str(err.value) and field in str(err.value) and accepted in str(err.value)


def test_from_files_unknown_field_is_refused(tmp_path):
    path = _write_drives(tmp_path, lambda doc: doc["joints"][0].__setitem__("stifness_nm_per_rad", 1.0))
    with pytest.raises(RobotModelError, match=r"unknown field.*stifness_nm_per_rad"):
        RobotModel.from_files(_data_dir() / "lwr7.urdf", path)


def test_from_files_missing_and_broken_urdf(tmp_path):
    drives = _data_dir() / "lwr7_drives.yaml"
    with pytest.raises(RobotModelError, match=re.escape(str(tmp_path / "nope.urdf"))):
        RobotModel.from_files(tmp_path / "nope.urdf", drives)
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotModelError, match=r"broken.urdf"):
        RobotModel.from_files(broken, drives)


def test_joint_drive_validates_on_construction(model):
    with pytest.raises(RobotModelError, match=r"joint 'a1'.*motor_torque_limit_nm"):
        dataclasses.replace(model.drives[0], motor_torque_limit_nm=0.0)


def test_with_drives_requires_matching_names(model):
    renamed = [dataclasses.replace(d, name=f"x{i}") for i, d in enumerate(model.drives)]
    with pytest.raises(RobotModelError, match=r"do not match the URDF joints"):
        model.with_drives(renamed)
    undamped = model.with_drives([dataclasses.replace(d, damping_nms_per_rad=0.0) for d in model.drives])
    assert undamped.drive_vector("damping_nms_per_rad").max() == 0.0
    np.testing.assert_array_equal(undamped.gravity(np.ones(7)), model.gravity(np.ones(7)))


def test_each_model_has_its_own_pinocchio_data():
    a, b = RobotModel.default(), RobotModel.default()
    assert a._data is not b._data
    q = np.full(7, 0.4)
    ga = a.gravity(q)
    b.gravity(np.zeros(7))
    np.testing.assert_array_equal(a.gravity(q), ga)


def test_shipped_urdf_is_what_the_design_script_generates():
    from robot_model import _lwr7_design

    assert (_data_dir() / "lwr7.urdf").read_text() == _lwr7_design.urdf_text()

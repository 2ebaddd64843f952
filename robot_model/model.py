"""Rigid-body terms of the link side of a flexible-joint arm, backed by Pinocchio.

The link dynamics of Albu-Schaeffer & Hirzinger 2001, eq. (2):

    M(q2) q2_dd + C(q2, q2_dot) q2_dot + g(q2) = tau + D K^-1 tau_dot

``RobotModel`` provides M (crba), g (computeGeneralizedGravity), dg/dq, C q2_dot,
forward dynamics (aba) and the energies, with U_G such that dU_G/dq = g (eq. 10),
plus the bounds a controller needs: alpha of eq. (12) (``gravity_gradient_bound``),
the range of m_ii, which depends on q_{i+1..N} only (eq. 5, ``inertia_range``),
and max |g_i| (``gravity_max``).  Axis indices are 0-based array indices:
the paper's axis 2 (Table 1) is ``axis=1``.

Gravity acts along -z with 9.81 m/s^2.  This package imports neither the plant
nor any controller: both use it.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.optimize

from .drives import MAX_DAMPING_RATE_PER_S, MAX_JOINT_MODE_RAD_PER_S, JointDrive, parse_drives_yaml
from .errors import RobotModelError
from .urdf_check import check_urdf_numbers

GRAVITY_M_PER_S2 = 9.81

# alpha of eq. (12) is the sup of ||dg/dq||_2; sampling + local refinement finds a
# lower estimate of that sup, so it is inflated by this factor to stay an upper bound.
GRAVITY_GRADIENT_SAFETY_FACTOR = 1.10
_SEED = 20010101  # fixed: the bounds must be the same in every process
_N_SAMPLES = 1500
_N_REFINE = 6
# a robot description is a few kB; anything this large is not one (e.g. /dev/zero)
MAX_FILE_BYTES = 16 << 20


def joint_vector(value, n: int, name: str, error: type[Exception] = RobotModelError) -> np.ndarray:
    """``value`` as a finite float array of shape (n,), or ``error`` naming ``name``."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (n,) \
            and np.isfinite(value).all():
        return value                # the cyclic case, without np.all's dispatch
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be {n} numbers, got {value!r}") from exc
    if arr.shape != (n,):
        raise error(f"{name} must have shape ({n},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} must be finite, got {arr.tolist()}")
    return arr


_EXTREMA_BY_TEXTS: dict[tuple[str, str], dict] = {}


class RobotModel:
    """Pinocchio-backed M, C, g of one arm plus its per-joint drives.

    Every instance owns its own ``pinocchio.Data``: it is not thread-safe, but two
    models never disturb each other.  Methods take array-likes of length
    ``n_joints`` and raise RobotModelError on a wrong shape or non-finite values.
    """

    def __init__(self, pin_model: pin.Model, drives: Sequence[JointDrive], source: str = "<memory>"):
        self._source = source
        names = _check_revolute_chain(pin_model, source)
        pin_model.gravity = pin.Motion(np.array([0.0, 0.0, -GRAVITY_M_PER_S2]), np.zeros(3))
        drives = tuple(drives)
        if len(drives) != len(names) or any(d.name != n for d, n in zip(drives, names)):
            raise RobotModelError(
                f"{source}: drives {[d.name for d in drives]} do not match the URDF joints {list(names)}; "
                "expected one JointDrive per joint, same names, same order"
            )
        self._model = pin_model
        self._data = pin_model.createData()
        self.n_joints: int = len(names)
        self.joint_names: tuple[str, ...] = names
        self.drives: tuple[JointDrive, ...] = drives
        self._cache: dict[object, object] = {}
        m0 = self.mass_matrix(np.zeros(self.n_joints))
        try:
            np.linalg.cholesky(m0)
        except np.linalg.LinAlgError as exc:
            raise RobotModelError(
                f"{source}: mass matrix at q = 0 is not positive definite; every link needs mass and inertia > 0"
            ) from exc
        _check_joint_modes(drives, np.diag(m0), source)

    # ---- construction -------------------------------------------------------------
    @classmethod
    def default(cls) -> "RobotModel":
        """The shipped 7-axis ``lwr7`` (robot_model/data/lwr7.urdf + lwr7_drives.yaml)."""
        data = importlib.resources.files("robot_model") / "data"
        urdf = (data / "lwr7.urdf").read_text()
        drives = (data / "lwr7_drives.yaml").read_text()
        return cls._from_texts(urdf, drives, "robot_model/data/lwr7.urdf", "robot_model/data/lwr7_drives.yaml")

    @classmethod
    def from_files(cls, urdf_path: str | Path, drives_yaml_path: str | Path) -> "RobotModel":
        """Load any URDF (revolute joints only) and its drive YAML; validates both."""
        texts = [read_text_file(urdf_path, "URDF"), read_text_file(drives_yaml_path, "drive YAML")]
        return cls._from_texts(texts[0], texts[1], str(urdf_path), str(drives_yaml_path))

    @classmethod
    def _from_texts(cls, urdf_text: str, drives_text: str, urdf_source: str, drives_source: str) -> "RobotModel":
        check_urdf_numbers(urdf_text, urdf_source)
        pin_model = _build_pinocchio_model(urdf_text, urdf_source)
        names = _check_revolute_chain(pin_model, urdf_source)
        _check_body_inertias(pin_model, urdf_source)
        drives = parse_drives_yaml(drives_text, drives_source, names)
        model = cls(pin_model, drives, source=urdf_source)
        # the extrema over the joint ranges (minutes of optimizer time in a slow guest) are
        # functions of the two texts alone: models loaded from the same texts share them
        model._cache = _EXTREMA_BY_TEXTS.setdefault((urdf_text, drives_text), model._cache)
        return model

    def with_drives(self, drives: Sequence[JointDrive]) -> "RobotModel":
        """A new model with the same links and other drives (e.g. zero damping for tests)."""
        return RobotModel(self._model.copy(), drives, source=self._source)

    # ---- parameters ---------------------------------------------------------------
    @property
    def name(self) -> str:
        """The URDF's robot name (``lwr7`` for the shipped arm)."""
        return self._model.name

    @property
    def source(self) -> str:
        """Where the model was loaded from (URDF path)."""
        return self._source

    @property
    def pin_model(self) -> pin.Model:
        """The Pinocchio model (shared, do not modify); create your own Data from it."""
        return self._model

    def drive_vector(self, field: str) -> np.ndarray:
        """One drive field for all joints as a new float array, e.g. ``"stiffness_nm_per_rad"``."""
        if field not in {f.name for f in dataclasses.fields(JointDrive)} or field in ("name", "position_limits_rad"):
            raise RobotModelError(f"drive_vector: unknown or non-scalar field {field!r}")
        return np.array([getattr(d, field) for d in self.drives], dtype=float)

    @property
    def position_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) link position limits from the drive file."""
        lims = np.array([d.position_limits_rad for d in self.drives], dtype=float)
        return lims[:, 0].copy(), lims[:, 1].copy()

    # ---- rigid-body terms ---------------------------------------------------------
    def _vec(self, x, name: str) -> np.ndarray:
        return joint_vector(x, self.n_joints, name)

    def mass_matrix(self, q) -> np.ndarray:
        """M(q), full symmetric (crba fills only the upper triangle)."""
        m = pin.crba(self._model, self._data, self._vec(q, "q"))
        return np.triu(m) + np.triu(m, 1).T

    def gravity(self, q) -> np.ndarray:
        """g(q) of eq. (2), N m."""
        return pin.computeGeneralizedGravity(self._model, self._data, self._vec(q, "q")).copy()

    def gravity_jacobian(self, q) -> np.ndarray:
        """dg/dq (n x n), N m/rad."""
        return pin.computeGeneralizedGravityDerivatives(self._model, self._data, self._vec(q, "q")).copy()

    def inverse_dynamics(self, q, v, a) -> np.ndarray:
        """M(q) a + C(q, v) v + g(q), N m (rnea): the link torques a motion needs."""
        return pin.rnea(self._model, self._data, self._vec(q, "q"), self._vec(v, "v"),
                        self._vec(a, "a")).copy()

    def coriolis_times_velocity(self, q, v) -> np.ndarray:
        """C(q, v) v, N m (nonLinearEffects minus gravity)."""
        q = self._vec(q, "q")
        nle = pin.nonLinearEffects(self._model, self._data, q, self._vec(v, "v")).copy()
        return nle - pin.computeGeneralizedGravity(self._model, self._data, q)

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """q_dd = M^-1 (tau - C v - g), rad/s^2 (aba)."""
        return pin.aba(self._model, self._data, self._vec(q, "q"), self._vec(v, "v"), self._vec(tau, "tau")).copy()

    def potential_energy(self, q) -> float:
        """U_G(q), J, with dU_G/dq = g(q) (eq. 10); zero with every COM at z = 0."""
        return float(pin.computePotentialEnergy(self._model, self._data, self._vec(q, "q")))

    def kinetic_energy(self, q, v) -> float:
        """1/2 v^T M(q) v, J."""
        return float(pin.computeKineticEnergy(self._model, self._data, self._vec(q, "q"), self._vec(v, "v")))

    # ---- bounds over configurations (cached) ----------------------------------------
    def _check_axis(self, axis: int) -> int:
        if isinstance(axis, bool) or not isinstance(axis, (int, np.integer)) or not 0 <= axis < self.n_joints:
            raise RobotModelError(f"axis must be a 0-based joint index in [0, {self.n_joints - 1}], got {axis!r}")
        return int(axis)

    def gravity_gradient_bound(self) -> float:
        """alpha of eq. (12): an upper bound of ||dg/dq||_2 over all configurations, N m/rad.

        g is 2 pi-periodic, so sampling q in [-pi, pi]^n covers every configuration
        (eq. 12 must hold for any q2, not only inside the limits).  1500 seeded samples,
        the best 6 refined by L-BFGS-B, then x GRAVITY_GRADIENT_SAFETY_FACTOR (1.10)
        because a sampled maximum can only underestimate the supremum.
        """
        key = "alpha"
        if key not in self._cache:
            lo = np.full(self.n_joints, -np.pi)
            hi = np.full(self.n_joints, np.pi)

            def norm(q):
                g = pin.computeGeneralizedGravityDerivatives(self._model, self._data, q)
                return float(np.linalg.norm(g, 2))

            self._cache[key] = GRAVITY_GRADIENT_SAFETY_FACTOR * _extremum(norm, lo, hi, maximize=True)
        return self._cache[key]  # type: ignore[return-value]

    def inertia_range(self, axis: int) -> tuple[float, float]:
        """(min, max) of m_ii(q) over the joint limits, kg m^2; axis is 0-based.

        m_ii depends on q_{i+1..N} only (eq. 5); sampled (seeded) + refined, cached.
        """
        i = self._check_axis(axis)
        key = ("inertia", i)
        if key not in self._cache:
            lo, hi = self.position_limits_rad

            def mii(q):
                return float(pin.crba(self._model, self._data, q)[i, i])

            self._cache[key] = (_extremum(mii, lo, hi, maximize=False), _extremum(mii, lo, hi, maximize=True))
        return self._cache[key]  # type: ignore[return-value]

    def derived(self, key, compute: Callable[[], object]) -> object:
        """``compute()``, once per ``key`` for models of the same URDF and drive texts: the
        cache of facts derived from the model (extrema over the joint ranges, checks of
        gains against it); ``key`` must say everything else the fact depends on."""
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    def coupled_inertia_range(self, axis: int) -> tuple[float, float]:
        """(min, max) of the link inertia axis ``axis`` (0-based) can meet in the arm, kg m^2.

        A joint moved with the other links held sees m_ii; with the other links free
        (their springs let them go, above their joints' own resonances) it sees
        1 / (M^-1)_ii <= m_ii.  The range runs from the smaller of the two minima to
        the largest m_ii; sampled (seeded) + refined like ``inertia_range``, cached.
        """
        i = self._check_axis(axis)
        key = ("coupled inertia", i)
        if key not in self._cache:
            lo, hi = self.position_limits_rad

            def free_inertia(q):
                m = np.triu(pin.crba(self._model, self._data, q))
                return float(1.0 / np.linalg.inv(m + np.triu(m, 1).T)[i, i])

            m_min, m_max = self.inertia_range(axis)
            self._cache[key] = (min(m_min, _extremum(free_inertia, lo, hi, maximize=False)), m_max)
        return self._cache[key]  # type: ignore[return-value]

    def gravity_max(self, axis: int) -> float:
        """max |g_i(q)| over the joint limits, N m; axis is 0-based (Table 1: axis=1)."""
        i = self._check_axis(axis)
        key = ("gmax", i)
        if key not in self._cache:
            lo, hi = self.position_limits_rad

            def gi(q):
                return abs(float(pin.computeGeneralizedGravity(self._model, self._data, q)[i]))

            self._cache[key] = _extremum(gi, lo, hi, maximize=True)
        return self._cache[key]  # type: ignore[return-value]

    def fastest_joint_mode_rad_per_s(self) -> float:
        """Highest natural frequency of the undamped flexible-joint system, rad/s.

        The larger of (a) the per-joint estimate max_i sqrt(k_i (1/J_i + 1/min m_ii))
        and (b) the highest eigenfrequency of the coupled linearization
        [[K, -K], [-K, K]] x = w^2 blockdiag(J, M(q)) x, maximized over the limits.
        (b) matters: with the arm straight, light roll links sit between collinear
        roll springs and form faster local modes than any single joint.
        Gravity stiffness (<= alpha << k) is neglected.  Cached.
        """
        key = "omega_max"
        if key not in self._cache:
            k = self.drive_vector("stiffness_nm_per_rad")
            j = self.drive_vector("motor_inertia_kgm2")
            per_joint = max(
                float(np.sqrt(k[i] * (1.0 / j[i] + 1.0 / self.inertia_range(i)[0]))) for i in range(self.n_joints)
            )
            kk = np.diag(k)
            stiff = np.block([[kk, -kk], [-kk, kk]])
            jj = np.diag(j)

            def omega(q):
                m = pin.crba(self._model, self._data, q)
                m = np.triu(m) + np.triu(m, 1).T
                w2 = scipy.linalg.eigh(stiff, scipy.linalg.block_diag(jj, m), eigvals_only=True)[-1]
                return float(np.sqrt(max(w2, 0.0)))

            lo, hi = self.position_limits_rad
            coupled = _extremum(omega, lo, hi, maximize=True, n_samples=300)
            self._cache[key] = max(per_joint, coupled)
        return self._cache[key]  # type: ignore[return-value]


def read_text_file(path: str | Path, label: str) -> str:
    """The UTF-8 text of ``path``; RobotModelError if unreadable, binary or huge."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:  # ValueError: a NUL in the path
        raise RobotModelError(f"{path}: cannot read the {label} file: "
                              f"{getattr(exc, 'strerror', None) or exc}") from exc
    if len(data) > MAX_FILE_BYTES:
        raise RobotModelError(f"{path}: the {label} file is larger than {MAX_FILE_BYTES >> 20} MiB; "
                              f"expected a text file of a few kB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RobotModelError(f"{path}: the {label} file is not UTF-8 text (byte {data[exc.start]:#04x} "
                              f"at offset {exc.start}); expected a text file, not a binary one") from exc


def _build_pinocchio_model(urdf_text: str, source: str) -> pin.Model:
    """pin.buildModelFromXML, with urdfdom's console errors turned into RobotModelError.

    urdfdom prints to file descriptor 2 and may go on after an error with the
    element dropped; its output is captured, and an error in it refuses the file.
    """
    pin_model, failure = None, None
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2: parse without capturing
        saved = None
    try:
        with tempfile.TemporaryFile() as capture:
            if saved is not None:
                os.dup2(capture.fileno(), 2)
            try:
                pin_model = pin.buildModelFromXML(urdf_text)
            except (RuntimeError, ValueError) as exc:
                failure = exc
            finally:
                if saved is not None:
                    os.dup2(saved, 2)
            capture.seek(0)
            output = capture.read().decode("utf-8", "replace")
    finally:
        if saved is not None:
            os.close(saved)
    errors = [" ".join(line.split()[1:]) for line in output.splitlines() if line.startswith("Error:")]
    if pin_model is None:
        detail = errors[0] if errors else " ".join(str(failure).split())
        raise RobotModelError(f"{source}: Pinocchio cannot parse the URDF: {detail}") from failure
    if errors:
        raise RobotModelError(f"{source}: the URDF parser reports: {errors[0]}")
    if output:
        sys.stderr.write(output)  # not an error: pass it on
    return pin_model


def _check_body_inertias(pin_model: pin.Model, source: str) -> None:
    """Every body Pinocchio built has a finite mass >= 0, COM and rotational inertia."""
    for jid in range(1, pin_model.njoints):
        inertia = pin_model.inertias[jid]
        values = np.concatenate([[inertia.mass], inertia.lever, np.ravel(inertia.inertia),
                                 np.ravel(pin_model.jointPlacements[jid].homogeneous)])
        if not np.all(np.isfinite(values)) or inertia.mass < 0:
            raise RobotModelError(f"{source}: the body moved by joint '{pin_model.names[jid]}' has a "
                                  "non-finite or negative mass, centre of mass, inertia or placement; "
                                  "expected finite numbers, mass >= 0")


def _check_joint_modes(drives: Sequence[JointDrive], link_inertia_kgm2: np.ndarray, source: str) -> None:
    """Each drive against its link inertia m_ii(0): joint mode and damping rate in range."""
    for d, m in zip(drives, link_inertia_kgm2):
        k, j = d.stiffness_nm_per_rad, d.motor_inertia_kgm2
        mode = math.sqrt(k * (1.0 / j + 1.0 / m))
        if mode > MAX_JOINT_MODE_RAD_PER_S:
            raise RobotModelError(
                f"{source}: joint '{d.name}': stiffness {k:g} N m/rad between motor inertia {j:g} and "
                f"link inertia m_ii = {m:.4g} kg m^2 (at q = 0) gives a joint mode of {mode:.4g} rad/s "
                f"({mode / (2 * math.pi):.4g} Hz); expected at most {MAX_JOINT_MODE_RAD_PER_S:.4g} rad/s "
                f"(500 Hz, the Nyquist frequency of the 1 ms joint loop): a softer drive or heavier link")
        rate = d.damping_nms_per_rad * (1.0 / j + 1.0 / m) + d.viscous_friction_nms_per_rad / j
        if rate > MAX_DAMPING_RATE_PER_S:
            raise RobotModelError(
                f"{source}: joint '{d.name}': damping {d.damping_nms_per_rad:g} N m s/rad on link inertia "
                f"m_ii = {m:.4g} kg m^2 (at q = 0) is a damping rate of {rate:.4g} 1/s; expected at most "
                f"{MAX_DAMPING_RATE_PER_S:g} 1/s (a time constant of at least one 1 ms period)")


def _check_revolute_chain(pin_model: pin.Model, source: str) -> tuple[str, ...]:
    names = tuple(pin_model.names[1:])
    if pin_model.njoints < 2:
        raise RobotModelError(f"{source}: the URDF has no movable joint; expected revolute joints")
    for jid in range(1, pin_model.njoints):
        joint = pin_model.joints[jid]
        if joint.nq != 1 or joint.nv != 1 or "R" not in joint.shortname():
            raise RobotModelError(
                f"{source}: joint '{pin_model.names[jid]}' is {joint.shortname()}; only revolute (1-DoF, limited) "
                "joints are supported"
            )
    return names


def _extremum(
    fun: Callable[[np.ndarray], float],
    lower: np.ndarray,
    upper: np.ndarray,
    maximize: bool,
    n_samples: int = _N_SAMPLES,
    n_refine: int = _N_REFINE,
) -> float:
    """Global min/max of ``fun`` over the box: seeded samples (+ q = 0, centre) then L-BFGS-B."""
    rng = np.random.default_rng(_SEED)
    n = lower.size
    samples = rng.uniform(lower, upper, size=(n_samples, n))
    samples = np.vstack([np.clip(np.zeros(n), lower, upper), (lower + upper) / 2, samples])
    sign = -1.0 if maximize else 1.0
    values = np.array([sign * fun(np.ascontiguousarray(s)) for s in samples])
    best = float(values.min())
    for idx in np.argsort(values)[:n_refine]:
        res = scipy.optimize.minimize(
            lambda q: sign * fun(np.ascontiguousarray(q)),
            samples[idx],
            method="L-BFGS-B",
            bounds=list(zip(lower, upper)),
            options={"maxiter": 200},
        )
        if np.isfinite(res.fun):
            best = min(best, float(res.fun))
    return sign * best

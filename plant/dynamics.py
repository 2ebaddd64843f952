"""Flexible-joint arm dynamics (Spong model, Albu-Schaeffer & Hirzinger 2001, eqs. 1-4).

State x = (q1, q1_dot, q2, q2_dot), each of length n (q1 motor, q2 link, rad):

    J q1_dd = tau_m - tau_s - tau_F                                   (eq. 1)
    M(q2) q2_dd + C(q2, q2_dot) q2_dot + g(q2) = tau_s                (eq. 2)
    tau_s = K (q1 - q2) + D (q1_dot - q2_dot)  ( = tau + D K^-1 tau_dot )
    tau   = K (q1 - q2)          spring torque, what the torque sensor measures (eq. 3)

q2_dd comes from Pinocchio's aba.  J, K, D, d1 are diagonal (RobotModel drives).

Friction, eq. (4), per joint, with breakaway torque F = tau_C + mu |tau| and the
rotor's net driving torque n = tau_m - tau_s:

    |q1_dot| >  eps:  tau_F = F sign(q1_dot) + d1 q1_dot
    |q1_dot| <= eps:  tau_F = clip(n + b q1_dot, -F, F),   b = J / T_stick

The paper's sticking branch reads tau_F = tau_m; physically stiction balances
the torque that drives the rotor, tau_m - tau_s, so that is what is used
(Karnopp-style): a rotor at rest stays at rest while |n| < F and breaks away
above F (then tau_F = F sign(n), no viscous part, as eq. 4).  The b q1_dot term
makes a rotor that enters the band with a small speed stop within ~T_stick
instead of creeping at up to eps forever; it is saturated by F like the rest.
eps is the paper's small simulation band (default 1e-3 rad/s).

Integration: tau_m is held over [t, t + period_s] (zero-order hold) and the
state advances by classical RK4 in equal sub-steps h.  Default h from the
fastest mode omega_max of the undamped linearized system
(RobotModel.fastest_joint_mode_rad_per_s): h omega_max <= 0.3.  RK4 on an
undamped oscillator is stable up to h omega = 2.83; at 0.3 its per-step
amplitude error is (h omega)^6 / 144 = 5e-6 and phase error (h omega)^5 / 120
= 2e-5 rad, so even the fastest mode keeps its energy to ~1 % over 1 s and the
slow joint modes (~10 Hz) are exact to far below sensor resolution.  For the
default lwr7, omega_max = 858 rad/s (137 Hz) -> 3 sub-steps per 1 ms.

Call pattern: each RK4 stage is one Pinocchio ``aba`` (the rigid-body part) and
one call into ``rk4.c`` (springs, friction, motor side, the stage and the
update), so a 1 ms period is 12 ``aba`` calls and 13 C calls, no numpy.  The C
performs the same IEEE operations in the same order as a numpy formulation
would (no FMA contraction): tests/test_plant_integrator.py holds it to that
formulation bit for bit.

Brakes: an engaged brake locks that axis's motor (q1_dot = 0, q1_dd = 0; tau_m
ignored); the link still moves through the spring.  It is the plant's safe
state for an axis whose joint DSP asks for it or falls silent.

The plant never saturates tau_m (that is the controller's job) and never
imports a controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from robot_model import RobotModel
from robot_model.model import joint_vector

from ._rk4 import ffi as _ffi, lib as _rk4
from .errors import PlantError
from .sensors import SensorModel, Sensors

# RK4 accuracy bound for the default sub-step, see module docstring.
MAX_SUBSTEP_TIMES_OMEGA = 0.3
DEFAULT_STICTION_VELOCITY_RAD_PER_S = 1e-3
DEFAULT_STICTION_TIME_CONSTANT_S = 2e-3


@dataclass(frozen=True)
class PlantState:
    """Snapshot of the plant state (copies; arrays of length n)."""

    q1_rad: np.ndarray
    q1_dot_rad_per_s: np.ndarray
    q2_rad: np.ndarray
    q2_dot_rad_per_s: np.ndarray


class FlexibleJointPlant:
    """Integrates eqs. (1)-(4) for the arm described by ``model``.

    ``substeps_per_period``: fixed RK4 sub-steps per ``step`` call; None derives
    them from the fastest mode (h omega_max <= 0.3).  ``friction=False`` drops
    tau_F entirely (for energy and Lyapunov checks).  ``sensor_model`` defaults to
    ``SensorModel(model)`` (quantized, noiseless).  ``stiction_velocity_rad_per_s``
    is eps of eq. (4); ``stiction_time_constant_s`` is T_stick (b = J / T_stick),
    which must stay well above the sub-step h (RK4 needs h / T_stick < 2.7).
    Construction computes the model's fastest mode once (~1 s, cached per model).
    """

    def __init__(
        self,
        model: RobotModel,
        substeps_per_period: int | None = None,
        friction: bool = True,
        sensor_model: SensorModel | None = None,
        stiction_velocity_rad_per_s: float = DEFAULT_STICTION_VELOCITY_RAD_PER_S,
        stiction_time_constant_s: float = DEFAULT_STICTION_TIME_CONSTANT_S,
    ):
        if not isinstance(model, RobotModel):
            raise PlantError(f"model must be a robot_model.RobotModel, got {type(model).__name__}")
        if substeps_per_period is not None and (
            isinstance(substeps_per_period, bool) or not isinstance(substeps_per_period, int) or substeps_per_period < 1
        ):
            raise PlantError(f"substeps_per_period must be an int >= 1 or None, got {substeps_per_period!r}")
        for name, value in (
            ("stiction_velocity_rad_per_s", stiction_velocity_rad_per_s),
            ("stiction_time_constant_s", stiction_time_constant_s),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise PlantError(f"{name} must be a finite number > 0, got {value!r}")
        self.model = model
        self._friction = bool(friction)
        self.sensor_model = sensor_model if sensor_model is not None else SensorModel(model)
        n = model.n_joints
        self.n_joints = n
        self._n = n
        self._pin_model = model.pin_model
        self._pin_data = self._pin_model.createData()  # own Data: never shared with the RobotModel

        self._j = model.drive_vector("motor_inertia_kgm2")
        self._inv_j = 1.0 / self._j
        self._k = model.drive_vector("stiffness_nm_per_rad")
        self._d = model.drive_vector("damping_nms_per_rad")
        self._d1 = model.drive_vector("viscous_friction_nms_per_rad")
        self._tau_c = model.drive_vector("coulomb_friction_nm")
        self._mu = model.drive_vector("torque_dependent_friction")
        self._eps = float(stiction_velocity_rad_per_s)
        self._t_stick = float(stiction_time_constant_s)
        self._b_stick = self._j / self._t_stick

        self._fixed_substeps = substeps_per_period
        self._omega_max = model.fastest_joint_mode_rad_per_s() if substeps_per_period is None else None
        self._substep_cache: tuple[float, int] | None = None

        # Preallocated buffers: the hot loop allocates nothing but aba's result.
        self._x = np.zeros(4 * n)  # layout [q1, q2, q1_dot, q2_dot]: velocities contiguous
        self._x_saved = np.zeros(4 * n)
        self._xt = np.zeros(4 * n)
        self._k_bufs = [np.zeros(4 * n) for _ in range(4)]
        self._tau_m = np.zeros(n)
        self._tau = np.zeros(n)
        self._tau_s = np.zeros(n)
        self._xv = self._views(self._x)
        self._xt_q2, self._xt_v2 = self._xt[n : 2 * n], self._xt[3 * n :]
        self._brakes = np.zeros(n, dtype=bool)
        self._time_s = 0.0
        self._c_params = self._make_stage_params()
        self._c_work = self._make_work()
        self.reset(np.zeros(n))

    @property
    def friction(self) -> bool:
        """Whether tau_F of eq. (4) acts (False: frictionless, for energy checks)."""
        return self._friction

    @friction.setter
    def friction(self, on: bool) -> None:
        self._friction = bool(on)
        self._c_params.friction = int(self._friction)

    def _views(self, x: np.ndarray):
        n = self._n
        return (x[:n], x[n : 2 * n], x[2 * n : 3 * n], x[3 * n :], x[2 * n :])

    # ---- state -----------------------------------------------------------------
    def _vec(self, value, name: str) -> np.ndarray:
        return joint_vector(value, self._n, name, PlantError)

    def reset(self, q2_rad, q1_rad=None, q2_dot_rad_per_s=None, q1_dot_rad_per_s=None, time_s: float = 0.0) -> None:
        """Set the state.  Default q1 = q2 + K^-1 g(q2): static equilibrium (eq. 17); velocities 0."""
        q2 = self._vec(q2_rad, "q2_rad")
        if q1_rad is None:
            g = pin.computeGeneralizedGravity(self._pin_model, self._pin_data, q2)
            q1 = q2 + g / self._k
        else:
            q1 = self._vec(q1_rad, "q1_rad")
        v2 = np.zeros(self._n) if q2_dot_rad_per_s is None else self._vec(q2_dot_rad_per_s, "q2_dot_rad_per_s")
        v1 = np.zeros(self._n) if q1_dot_rad_per_s is None else self._vec(q1_dot_rad_per_s, "q1_dot_rad_per_s")
        if not (isinstance(time_s, (int, float)) and math.isfinite(time_s)):
            raise PlantError(f"time_s must be a finite number, got {time_s!r}")
        n = self._n
        self._x[:n] = q1
        self._x[n : 2 * n] = q2
        self._x[2 * n : 3 * n] = v1
        self._x[3 * n :] = v2
        self._time_s = float(time_s)

    @property
    def state(self) -> PlantState:
        q1, q2, v1, v2, _ = self._xv
        return PlantState(q1.copy(), v1.copy(), q2.copy(), v2.copy())

    def positions_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """(q1, q2): read-only views of the state, no copy (valid until the next step)."""
        q1, q2 = self._xv[0].view(), self._xv[1].view()
        q1.flags.writeable = q2.flags.writeable = False
        return q1, q2

    def snapshot(self) -> tuple:
        """Everything ``step`` changes, for ``restore``: state, time and brakes."""
        return self._x.copy(), self._time_s, self._brakes.copy()

    def restore(self, snapshot: tuple) -> None:
        """Back to a ``snapshot()``: a period integrated on a wrong input, undone."""
        x, time_s, brakes = snapshot
        self._x[:] = x
        self._time_s = time_s
        self._brakes[:] = brakes

    @property
    def brakes(self) -> np.ndarray:
        """Which axes have their brake engaged (copy)."""
        return self._brakes.copy()

    def set_brakes(self, engaged) -> None:
        """Engage (True) or release (False) each axis's brake; engaging stops the motor at once."""
        mask = np.asarray(engaged, dtype=bool)
        if mask.shape != (self._n,):
            raise PlantError(f"brakes must have shape ({self._n},), got {mask.shape}")
        self._brakes[:] = mask
        self._xv[2][mask] = 0.0

    @property
    def time_s(self) -> float:
        return self._time_s

    def joint_torque(self) -> np.ndarray:
        """tau = K (q1 - q2), N m (eq. 3), unquantized."""
        q1, q2 = self._xv[0], self._xv[1]
        return self._k * (q1 - q2)

    def read_sensors(self) -> Sensors:
        """The sensor model's reading of the current state."""
        return self.sensor_model.read_positions(self._xv[0], self._xv[1])

    def total_energy(self) -> float:
        """1/2 q1_d^T J q1_d + 1/2 q2_d^T M q2_d + 1/2 (q1-q2)^T K (q1-q2) + U_G(q2), J."""
        q1, q2, v1, v2, _ = self._xv
        dq = q1 - q2
        kinetic_link = pin.computeKineticEnergy(self._pin_model, self._pin_data, q2, v2)
        potential_g = pin.computePotentialEnergy(self._pin_model, self._pin_data, q2)
        return float(0.5 * v1 @ (self._j * v1) + kinetic_link + 0.5 * dq @ (self._k * dq) + potential_g)

    # ---- integration --------------------------------------------------------------
    def substeps_for(self, period_s: float) -> int:
        """RK4 sub-steps used for one ``step`` of ``period_s``."""
        if self._fixed_substeps is not None:
            return self._fixed_substeps
        cache = self._substep_cache
        if cache is not None and cache[0] == period_s:
            return cache[1]
        count = max(1, math.ceil(period_s * self._omega_max / MAX_SUBSTEP_TIMES_OMEGA - 1e-9))
        self._substep_cache = (period_s, count)
        return count

    def step(self, tau_m_nm, period_s: float) -> None:
        """Advance by ``period_s`` with the motor torques ``tau_m_nm`` held constant (ZOH)."""
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise PlantError(f"period_s must be a finite number > 0 (seconds), got {period_s!r}")
        tau = self._tau_m
        try:
            tau[:] = tau_m_nm
        except (TypeError, ValueError) as exc:
            raise PlantError(
                f"tau_m_nm must have shape ({self._n},) (one motor torque per joint, N m), "
                f"got {np.shape(tau_m_nm)}"
            ) from exc
        if np.ndim(tau_m_nm) != 1:
            raise PlantError(f"tau_m_nm must have shape ({self._n},), got shape {np.shape(tau_m_nm)}")
        if not np.isfinite(tau).all():
            raise PlantError(f"tau_m_nm must be finite, got {tau.tolist()}")

        substeps = self.substeps_for(period_s)
        h = period_s / substeps
        x = self._x
        np.copyto(self._x_saved, x)
        begin, stage, aba, from_buffer = _rk4.pfj_substep_begin, _rk4.pfj_stage, pin.aba, _ffi.from_buffer
        w, q2t, v2t, tau_s = self._c_work, self._xt_q2, self._xt_v2, self._tau_s
        model, data, world = self._pin_model, self._pin_data, pin.Convention.WORLD
        for _ in range(substeps):
            # per stage: q2_dd from Pinocchio, the rest in C (rk4.c)
            begin(w)
            stage(w, 0, h, from_buffer("double[]", aba(model, data, q2t, v2t, tau_s, world)))
            stage(w, 1, h, from_buffer("double[]", aba(model, data, q2t, v2t, tau_s, world)))
            stage(w, 2, h, from_buffer("double[]", aba(model, data, q2t, v2t, tau_s, world)))
            stage(w, 3, h, from_buffer("double[]", aba(model, data, q2t, v2t, tau_s, world)))
        if not np.isfinite(x).all():
            np.copyto(x, self._x_saved)
            raise PlantError(
                f"state became non-finite while integrating {period_s} s with tau_m = {tau.tolist()}; "
                "state restored to before this step"
            )
        self._time_s += period_s

    def _make_stage_params(self):
        """The C stage kernel's parameters: pointers into arrays this plant keeps."""
        n = self._n
        c = _ffi.new("pfj_params_t *")
        self._c_keep = [np.ascontiguousarray(a, dtype=np.float64) for a in
                        (self._k, self._d, self._inv_j, self._d1, self._tau_c, self._mu,
                         self._b_stick)]
        (c.stiffness, c.damping, c.inv_inertia, c.viscous, c.coulomb, c.mu,
         c.b_stick) = (_ffi.from_buffer("double[]", a) for a in self._c_keep)
        c.braked = _ffi.from_buffer("uint8_t[]", self._brakes.view(np.uint8))
        c.n, c.eps, c.friction = n, self._eps, int(self._friction)
        return c

    def _make_work(self):
        buf = lambda a: _ffi.from_buffer("double[]", a)  # noqa: E731
        w = _ffi.new("pfj_work_t *")
        w.params = self._c_params
        self._c_bufs = [buf(a) for a in (self._x, self._xt, self._tau, self._tau_s, self._tau_m,
                                         *self._k_bufs)]
        w.x, w.xt, w.tau, w.tau_s, w.tau_m = self._c_bufs[:5]
        for i in range(4):
            w.k[i] = self._c_bufs[5 + i]
        return w

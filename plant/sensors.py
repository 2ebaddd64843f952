"""Joint sensors of the flexible-joint plant: motor encoder q1, link encoder q2, torque tau.

    q1_meas  = Q(q1 + offset_q1 + n_q1,   counts_q1)
    q2_meas  = Q(q2 + offset_q2 + n_q2,   counts_q2)
    tau_meas = Q(K (q1 - q2) + offset_tau + n_tau, 1 / lsb_tau)     (eq. 3: the spring torque)

with Q(x, c) = round(x c) / c (round half to even; |error| <= 1/(2c)) and
n_* ~ N(0, std^2) from a seeded numpy Generator.  Resolutions come from the
JointDrive of each joint.  Default: quantization on, no noise, no offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .errors import PlantError

if TYPE_CHECKING:
    from robot_model import RobotModel

    from .dynamics import PlantState


@dataclass(frozen=True)
class Sensors:
    """One reading of every joint's sensors (arrays of length n)."""

    q1_rad: np.ndarray
    q2_rad: np.ndarray
    tau_nm: np.ndarray


# the seeded sensor noise a scenario's ``sensor_noise: true`` switches on (std devs)
SENSOR_NOISE = dict(q1_noise_std_rad=2e-6, q2_noise_std_rad=1e-5, tau_noise_std_nm=0.05)


class SensorModel:
    """Quantization, seeded Gaussian noise and constant offset of q1, q2 and tau.

    Each noise/offset argument is a scalar (all joints) or a length-n array.
    """

    def __init__(
        self,
        model: "RobotModel",
        quantize: bool = True,
        q1_noise_std_rad=0.0,
        q2_noise_std_rad=0.0,
        tau_noise_std_nm=0.0,
        q1_offset_rad=0.0,
        q2_offset_rad=0.0,
        tau_offset_nm=0.0,
        seed: int | None = 0,
    ):
        n = model.n_joints
        self.n_joints = n
        self.quantize = bool(quantize)
        self._stiffness = model.drive_vector("stiffness_nm_per_rad")
        self.q1_counts_per_rad = model.drive_vector("motor_encoder_counts_per_rad")
        self.q2_counts_per_rad = model.drive_vector("link_encoder_counts_per_rad")
        self.tau_lsb_nm = model.drive_vector("torque_sensor_lsb_nm")
        self._tau_counts_per_nm = 1.0 / self.tau_lsb_nm
        self._std = tuple(
            _per_joint(v, n, name, nonnegative=True)
            for v, name in (
                (q1_noise_std_rad, "q1_noise_std_rad"),
                (q2_noise_std_rad, "q2_noise_std_rad"),
                (tau_noise_std_nm, "tau_noise_std_nm"),
            )
        )
        self._offset = tuple(
            _per_joint(v, n, name, nonnegative=False)
            for v, name in (
                (q1_offset_rad, "q1_offset_rad"),
                (q2_offset_rad, "q2_offset_rad"),
                (tau_offset_nm, "tau_offset_nm"),
            )
        )
        self._noisy = any(bool(np.any(s > 0)) for s in self._std)
        self._offsets = np.stack(self._offset)
        self._counts = np.stack((self.q1_counts_per_rad, self.q2_counts_per_rad,
                                 self._tau_counts_per_nm))
        for fixed in (self.q1_counts_per_rad, self.q2_counts_per_rad, self.tau_lsb_nm,
                      self._counts, self._offsets):
            fixed.flags.writeable = False      # read once into _counts: set at construction
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            # numpy would raise a bare ValueError/TypeError
            raise PlantError(f"seed must be None or an integer >= 0, got {seed!r}")
        self.rng = np.random.default_rng(seed)

    def read(self, state: "PlantState") -> Sensors:
        """Sensor values for ``state`` (draws noise from the model's Generator if enabled)."""
        return self.read_positions(state.q1_rad, state.q2_rad)

    def read_positions(self, q1_rad, q2_rad) -> Sensors:
        """``read`` of motor and link positions (the spring torque follows from them),
        as one (3, n) array: a few numpy calls a cycle, not one per signal."""
        q1 = np.asarray(q1_rad, dtype=float)
        q2 = np.asarray(q2_rad, dtype=float)
        if q1.shape != (self.n_joints,) or q2.shape != (self.n_joints,):
            raise PlantError(f"state must hold {self.n_joints} joints, got q1 {q1.shape}, q2 {q2.shape}")
        x = np.empty((3, self.n_joints))
        x[0], x[1] = q1, q2
        np.subtract(q1, q2, out=x[2])
        x[2] *= self._stiffness
        x += self._offsets
        if self._noisy:
            for row, std in zip(x, self._std):       # q1, q2, tau: the Generator's order
                row += std * self.rng.standard_normal(self.n_joints)
        if self.quantize:
            counts = self._counts
            np.multiply(x, counts, out=x)
            np.round(x, out=x)
            np.divide(x, counts, out=x)
        return Sensors(q1_rad=x[0], q2_rad=x[1], tau_nm=x[2])


def _per_joint(value, n: int, name: str, nonnegative: bool) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    except (TypeError, ValueError) as exc:
        raise PlantError(f"{name} must be a number or {n} numbers, got {value!r}") from exc
    if not np.all(np.isfinite(arr)) or (nonnegative and np.any(arr < 0)):
        accepted = "finite and >= 0" if nonnegative else "finite"
        raise PlantError(f"{name} must be {accepted}, got {arr.tolist()}")
    return arr

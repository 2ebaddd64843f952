"""The plant's RK4 written in numpy, operation by operation as the plant did
before its stages moved to C (plant/rk4.c): the reference the C stages are held
to, bit for bit.  Parameters are read off a FlexibleJointPlant; the state is
this class's own."""
from __future__ import annotations

import numpy as np
import pinocchio as pin


class NumpyRk4:
    def __init__(self, plant):
        n = plant.n_joints
        self.n, self.plant = n, plant
        self.model, self.data = plant.model.pin_model, plant.model.pin_model.createData()
        self.x = np.concatenate([plant.state.q1_rad, plant.state.q2_rad,
                                 plant.state.q1_dot_rad_per_s, plant.state.q2_dot_rad_per_s])
        self.brakes = np.zeros(n, dtype=bool)
        self.friction = plant.friction

    def _f(self, x, tau_m):
        n, pl = self.n, self.plant
        q1, q2, v1, v2 = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        tau = pl._k * (q1 - q2)
        ts = pl._d * (v1 - v2)
        ts = ts + tau
        a2 = pin.aba(self.model, self.data, q2, v2, ts, pin.Convention.WORLD)
        a1 = tau_m - ts
        if self.friction:
            fmax = np.abs(tau) * pl._mu
            fmax = fmax + pl._tau_c
            stick = pl._b_stick * v1
            stick = stick + a1
            stick = np.minimum(stick, fmax)
            stick = np.maximum(stick, -fmax)
            slip = np.copysign(fmax, v1) + pl._d1 * v1
            stick = np.where(np.abs(v1) > pl._eps, slip, stick)
            a1 = a1 - stick
        a1 = a1 * pl._inv_j
        k = np.concatenate([v1, v2, a1, a2])
        k[:n][self.brakes] = 0.0
        k[2 * n:3 * n][self.brakes] = 0.0
        return k

    def step(self, tau_m, period_s: float) -> None:
        substeps = self.plant.substeps_for(period_s)
        h = period_s / substeps
        tau_m = np.asarray(tau_m, dtype=float)
        x = self.x
        for _ in range(substeps):
            k1 = self._f(x, tau_m)
            k2 = self._f(k1 * (0.5 * h) + x, tau_m)
            k3 = self._f(k2 * (0.5 * h) + x, tau_m)
            k4 = self._f(k3 * h + x, tau_m)
            acc = (k2 + k3) * 2.0
            acc = acc + k1
            acc = acc + k4
            x = x + acc * (h / 6.0)
        self.x = x

    def set_brakes(self, engaged) -> None:
        self.brakes = np.asarray(engaged, dtype=bool).copy()
        self.x[2 * self.n:3 * self.n][self.brakes] = 0.0

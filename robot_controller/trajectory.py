"""Link set-point interpolation: steps, ramps and quintic point-to-point moves.

A ``Trajectory`` starts at ``initial_rad`` and applies ``Move``s in start-time
order; each move goes from wherever the set-point is when it starts to its
target.  The quintic uses s(u) = 10u^3 - 15u^4 + 6u^5, u = (t - start)/duration,
which starts and ends at rest with zero acceleration.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import TrajectoryError

MOVE_KINDS = ("step", "ramp", "quintic")
# peak of ds/du: a ramp moves at its mean speed, the quintic at 15/8 of it (u = 1/2)
_PEAK_RATE = {"ramp": 1.0, "quintic": 15.0 / 8.0}


@dataclass(frozen=True)
class Move:
    """Move the listed axes (0-based) to ``target_rad`` (one value per listed axis)."""

    kind: str
    axes: tuple[int, ...]
    target_rad: tuple[float, ...]
    start_s: float = 0.0
    duration_s: float = 0.0

    def __post_init__(self):
        if self.kind not in MOVE_KINDS:
            raise TrajectoryError(f"move kind {self.kind!r}: must be one of {MOVE_KINDS}")
        if len(self.axes) != len(self.target_rad) or not self.axes:
            raise TrajectoryError(f"move needs one target per axis, got axes {self.axes} "
                                  f"and targets {self.target_rad}")
        for name, value in (("start_s", self.start_s), ("duration_s", self.duration_s),
                            *((f"target_rad[{i}]", v) for i, v in enumerate(self.target_rad))):
            if not math.isfinite(value):
                raise TrajectoryError(f"move {name} = {value}: must be finite")
        if self.start_s < 0 or self.duration_s < 0:
            raise TrajectoryError(f"move start_s = {self.start_s}, duration_s = {self.duration_s}: "
                                  "both must be >= 0")
        if self.kind != "step" and self.duration_s <= 0:
            raise TrajectoryError(f"a {self.kind} move needs duration_s > 0")


def quintic_blend(u: float) -> float:
    u = min(1.0, max(0.0, u))
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


class Trajectory:
    """q2d(t) for all n axes."""

    def __init__(self, initial_rad: Sequence[float], moves: Sequence[Move] = (),
                 limits_rad: tuple[np.ndarray, np.ndarray] | None = None):
        self.initial_rad = np.array(initial_rad, dtype=float)
        n = self.initial_rad.size
        if not np.all(np.isfinite(self.initial_rad)):
            raise TrajectoryError(f"initial set-point {self.initial_rad}: must be finite")
        self.moves = tuple(sorted(moves, key=lambda m: m.start_s))
        for move in self.moves:
            bad = [a for a in move.axes if not 0 <= a < n]
            if bad:
                raise TrajectoryError(f"move axes {[a + 1 for a in bad]} do not exist: the arm "
                                      f"has axes 1..{n}")
        if limits_rad is not None:
            low, high = (np.asarray(x, dtype=float) for x in limits_rad)
            checks = [("initial", a, self.initial_rad[a]) for a in range(n)]
            checks += [(f"move at {m.start_s} s", a, t) for m in self.moves
                       for a, t in zip(m.axes, m.target_rad)]
            for what, axis, value in checks:
                if not low[axis] <= value <= high[axis]:
                    raise TrajectoryError(
                        f"{what}: axis {axis + 1} set-point {value:.4f} rad is outside its limits "
                        f"[{low[axis]:.4f}, {high[axis]:.4f}] rad")
        # start value of every move, resolved once
        self._starts: list[np.ndarray] = []
        current = self.initial_rad.copy()
        for move in self.moves:
            self._starts.append(current[list(move.axes)].copy())
            current[list(move.axes)] = move.target_rad
        self.final_rad = current

    def start_of(self, move: Move) -> np.ndarray:
        """Set-points of ``move.axes`` when ``move`` starts."""
        return self._starts[self.moves.index(move)].copy()

    @property
    def end_s(self) -> float:
        return max((m.start_s + m.duration_s for m in self.moves), default=0.0)

    def peak_steps_rad(self, period_s: float) -> list[tuple[Move | None, np.ndarray]]:
        """Per move, the largest change of each axis's set-point from one sampling
        instant (k * period_s) to the next; a step moves in one cycle.  The moves'
        start and end instants are sampled too, where one move cuts into another."""
        out = []
        for move, start in zip(self.moves, self._starts):
            steps = np.zeros(self.initial_rad.size)
            delta = np.abs(np.asarray(move.target_rad) - start)
            if move.kind == "step":
                steps[list(move.axes)] = delta
            else:
                steps[list(move.axes)] = delta * _PEAK_RATE[move.kind] * period_s / move.duration_s
            for t in (move.start_s, move.start_s + move.duration_s):
                k = math.floor(t / period_s)
                for k0 in (k - 1, k, k + 1):
                    if k0 >= 0:
                        jump = np.abs(self.sample((k0 + 1) * period_s) - self.sample(k0 * period_s))
                        steps = np.maximum(steps, jump)
            out.append((move, steps))
        return out

    def sample_derivatives(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q2d, its velocity, its acceleration) at ``t_s``, analytic; a step has none."""
        q = self.initial_rad.copy()
        v = np.zeros_like(q)
        acc = np.zeros_like(q)
        for move, start in zip(self.moves, self._starts):
            if t_s < move.start_s:
                break
            axes = list(move.axes)
            target = np.asarray(move.target_rad)
            if move.kind == "step" or t_s >= move.start_s + move.duration_s:
                q[axes], v[axes], acc[axes] = target, 0.0, 0.0
                continue
            d = move.duration_s
            u = (t_s - move.start_s) / d
            if move.kind == "ramp":
                s, ds, dds = u, 1.0, 0.0
            else:
                s = quintic_blend(u)
                ds = 30.0 * u * u * (1.0 - u) ** 2
                dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
            delta = target - start
            q[axes] = start + s * delta
            v[axes] = ds * delta / d
            acc[axes] = dds * delta / (d * d)
        return q, v, acc

    def sample(self, t_s: float) -> np.ndarray:
        """q2d at ``t_s``."""
        return self.sample_derivatives(t_s)[0]

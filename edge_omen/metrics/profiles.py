"""Motion profiles (static / linear / non-linear) and the class-speed tolerance that grows with time.

av2 fixes N future steps 0.5 s apart and `FORECAST_SCALAR = linspace(0, 1, N + 1)`: the tolerance at
future step j is `base + FORECAST_SCALAR[j] * v_class`. `Scaling` picks how the scalar is defined:

- "horizon" (default, av2's code with N changed): scalar_j = j / N, so at the horizon the tolerance is
  base + v_class whatever N is;
- "time": scalar_j = t_j / 3 s = j * 0.5 / 3, i.e. av2's N = 6 values extended in time (base + 2 v_class
  at 6 s).

With N = 6 the two are the same array, bit for bit.

Profile of a track with current position c and future points f_1..f_L (L >= 1):
    v = (f_1 - c) / 0.5;  thr = 1 + scalar_L * v_class
    static if |f_L - c| < thr, else linear if |f_L - (c + 0.5 L v)| < thr, else non-linear.
A prediction is classified on its highest-score mode over all of its T steps, with av2's quirk of
taking the scalar at the *number of modes* K instead of the number of steps (`PredictionScalar`).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..errors import BadInput

TIME_DELTA_S = 0.5
PROFILES: tuple[str, ...] = ("static", "linear", "non-linear")
STATIC, LINEAR, NONLINEAR = 0, 1, 2

Scaling = Literal["horizon", "time"]
PredictionScalar = Literal["modes", "steps"]  # "modes": av2's FORECAST_SCALAR[K]; "steps": scalar at T


def forecast_scalar(horizon_steps: int, scaling: Scaling = "horizon") -> np.ndarray:
    """(N + 1,) scalar per future step index 0..N."""
    if horizon_steps < 1:
        raise BadInput(f"horizon_steps {horizon_steps} must be at least 1")
    if scaling == "horizon":
        return np.linspace(0, 1, horizon_steps + 1)
    if scaling == "time":
        return np.linspace(0, horizon_steps * TIME_DELTA_S / 3.0, horizon_steps + 1)
    raise BadInput(f"unknown tolerance scaling {scaling!r}", "use 'horizon' or 'time'")


def scalar_at(j: np.ndarray, horizon_steps: int, scaling: Scaling) -> np.ndarray:
    """The scalar at (integer) step indices j, which may exceed N (then extrapolated by the same rule)."""
    table = forecast_scalar(horizon_steps, scaling)
    j = np.asarray(j, dtype=np.int64)
    per_step = 1.0 / horizon_steps if scaling == "horizon" else TIME_DELTA_S / 3.0
    return np.where(j <= horizon_steps, table[np.minimum(j, horizon_steps)], j * per_step)


def classify(current: np.ndarray, first: np.ndarray, final: np.ndarray, steps: np.ndarray,
             threshold: np.ndarray) -> np.ndarray:
    """Vectorised profile test. current, first, final: (M, 2); steps (M,) = number of future steps of the
    trajectory (its duration is 0.5 * steps); threshold (M,). Returns (M,) in {STATIC, LINEAR, NONLINEAR}."""
    velocity = (first - current) / TIME_DELTA_S
    linear_target = current + (steps * TIME_DELTA_S)[:, None] * velocity
    d_static = np.linalg.norm(final - current, axis=-1)
    d_linear = np.linalg.norm(final - linear_target, axis=-1)
    return np.where(d_static < threshold, STATIC, np.where(d_linear < threshold, LINEAR, NONLINEAR))


def trajectory_profile(current: np.ndarray, future: np.ndarray, cls: str | float, horizon_steps: int = 6,
                       scaling: Scaling = "horizon") -> str:
    """Profile of one GT trajectory, as mAP_f classifies it: current (2,), future (L, 2), 1 <= L <= N
    (av2 cuts futures at N). cls: a class name (either vocabulary) or a class speed in m/s."""
    from .classes import canonical, class_speed

    future = np.asarray(future, dtype=np.float64).reshape(-1, 2)
    if len(future) < 1:
        raise BadInput("a trajectory needs at least one future point to have a profile")
    speed = class_speed(canonical(cls, "trajectory_profile")) if isinstance(cls, str) else float(cls)
    L = np.array([len(future)])
    thr = 1.0 + scalar_at(L, horizon_steps, scaling) * speed
    cur = np.asarray(current, dtype=np.float64).reshape(1, 2)
    return PROFILES[int(classify(cur, future[:1], future[-1:], L, thr)[0])]

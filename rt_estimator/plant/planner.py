"""The model as a plant model: the volume it predicts under candidate heater plans.

The reservoir takes the heater as an input, so a copy of a pouch's reservoir state, run
forward with a candidate duty plan, says what the model expects that plan to do. The
markers of the future frames are not known. By default they are held at the model's
prediction of the next frame while the heater follows the plan, and at the end of each
plan step the volume is read from every horizon of the readout: a plan of S steps of
``step_frames`` thus gives S × n_h predicted volumes, at known times ahead. (Feeding back
the model's own one-frame prediction instead, ``feedback=True``, drifts: on the twin under
random duty its volumes 1–3 s ahead were 300 µL low, rmse 430–530 µL, where holding the
markers gave a bias of +10 µL and rmse 105–180 µL; the estimator's own 3 s prediction,
which cannot know the plan, 182 µL.)

This is the whole kernel need of :class:`.control.MPC`: one Numba function over the
public reservoir step (:func:`..core.reservoir.advance`) and the readout weights. It
does no I/O; the copy of the state comes from the caller (the estimator's slot).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..core.geometry import height, volume_per_mm
from ..core.model import Model
from ..core.readout import N_COORDS
from ..core.reservoir import advance

__all__ = ["Planner", "constant_plans"]


def constant_plans(duties: tuple[float, ...], steps: int) -> np.ndarray:
    """(C, steps) plans that each hold one duty, plus each duty then off after one step."""
    held = [[d] * steps for d in duties]
    pulse = [[d] + [0.0] * (steps - 1) for d in duties if d > 0 and steps > 1]
    return np.array(held + pulse, dtype=np.float64)


@nb.njit(cache=True, error_model="numpy")
def _roll(kind, w_in, aux, params, w_out, direct, scale, rest_l, rest_h, dv_dh, ring0, t0,
          u0, plans, step_frames, feedback, ring, t, u, z, feat, local, out):  # fmt: skip
    """out[c, s, k] ← volume at horizon k after step s of plan c, from the state (ring0, t0)."""
    n, n_f = ring.shape[2], feat.shape[0]
    n_h = out.shape[2]
    for c in range(plans.shape[0]):
        for r in range(ring0.shape[0]):
            for j in range(n):
                ring[0, r, j] = ring0[r, j]
        t[0] = t0
        for d in range(u0.shape[0]):
            u[d] = u0[d]
        for s in range(plans.shape[1]):
            for f in range(step_frames):
                if u.shape[0] > N_COORDS:
                    u[N_COORDS] = plans[c, s] / scale[N_COORDS]
                row = advance(kind, w_in, aux, params, u, ring, t, 0, z)
                for j in range(n):
                    feat[j] = ring[0, row, j]
                m = n
                if direct:
                    for d in range(u.shape[0]):
                        feat[n + d] = u[d]
                    m = n + u.shape[0]
                feat[n_f - 1] = 1.0
                last = f == step_frames - 1
                if not (last or feedback):
                    continue
                for k in range(n_h if last else 1):
                    for e in range(N_COORDS):
                        acc = w_out[n_f - 1, N_COORDS * k + e]
                        for j in range(m):
                            acc += feat[j] * w_out[j, N_COORDS * k + e]
                        if k == 0 and feedback:
                            u[e] = acc  # the next frame's input: the model's own prediction
                        local[e // 3, e % 3] = acc * scale[e] + rest_l[e]
                    if last:
                        out[c, s, k] = dv_dh * height(local, rest_h)


class Planner:
    """Predicted volumes of a pouch under each of ``plans`` (C, S): duty per plan step.

    ``step_frames`` frames per plan step (so the plans' time step is step_frames / fps).
    :meth:`predict` takes a copy of the pouch's reservoir state (ring (τ, N), t), the
    encoded input of its latest frame, its rest pose and its µL per mm.
    """

    def __init__(
        self, model: Model, plans: np.ndarray, step_frames: int, feedback: bool = False
    ) -> None:
        if feedback and model.horizons[0] != 1:
            raise ValueError(
                f"the planner feeds back the model's 1-frame prediction: its horizons "
                f"{model.horizons} must start with 1"
            )
        plans = np.ascontiguousarray(plans, dtype=np.float64)
        if plans.ndim != 2 or not np.all((plans >= 0) & (plans <= 1)):
            raise ValueError("plans must be (C, S) duties in [0, 1]")
        if step_frames < 1:
            raise ValueError(f"step_frames must be ≥ 1, got {step_frames}")
        self.model, self.plans, self.step_frames = model, plans, int(step_frames)
        self.feedback = feedback
        res = model.reservoir
        enc = model.encoding
        self._scale = np.asarray([*enc.scale[:N_COORDS], enc.heater_scale], dtype=np.float64)
        self._w_out = np.ascontiguousarray(model.w_out)
        self._ring = np.zeros((1, res.spec.tau, res.n_units))
        self._t = np.zeros(1, dtype=np.int64)
        self._u = np.zeros(res.n_inputs)
        self._z = np.zeros(res.n_units)
        self._feat = np.zeros(len(self._w_out))
        self._local = np.zeros((5, 3))
        self.out = np.zeros((len(plans), plans.shape[1], len(model.horizons)))
        self.step_s = self.step_frames / model.fps
        """Seconds per plan step."""
        ahead = np.arange(1, plans.shape[1] + 1)[:, None] * self.step_s
        self.ahead_s = ahead + (np.asarray(model.horizons_s) - 1 / model.fps)[None, :]
        """(S, n_h) how far ahead of now each predicted volume is, s."""

    def encode(
        self, markers_local: np.ndarray, rest_local: np.ndarray, heater: float
    ) -> np.ndarray:
        """The reservoir input of a frame given in the pouch's local frame (5, 3)."""
        u = np.empty(self.model.reservoir.n_inputs)
        u[:N_COORDS] = (np.asarray(markers_local).reshape(-1) - rest_local) / self._scale[:N_COORDS]
        if len(u) > N_COORDS:
            u[N_COORDS] = heater / self._scale[N_COORDS]
        return u

    def predict(self, ring: np.ndarray, t: int, u: np.ndarray, rest_local: np.ndarray,
                rest_height_mm: float, dv_dh: float | None = None) -> np.ndarray:  # fmt: skip
        """(C, S, n_h) predicted volumes (µL); a view, valid until the next call."""
        if dv_dh is None:
            dv_dh = volume_per_mm(self.model.geometry)
        kind, w_in, aux, params = self.model.reservoir.kernel_args
        _roll(kind, w_in, aux, params, self._w_out, self.model.direct_input, self._scale,
              np.ascontiguousarray(rest_local, dtype=np.float64).reshape(-1),
              float(rest_height_mm), float(dv_dh), np.ascontiguousarray(ring), int(t),
              np.ascontiguousarray(u, dtype=np.float64), self.plans, self.step_frames,
              self.feedback, self._ring, self._t, self._u, self._z, self._feat, self._local,
              self.out)  # fmt: skip
        return self.out

    def warm(self) -> None:
        """Compile (or load) the kernel now, on a scratch state."""
        res = self.model.reservoir
        ring = np.full((res.spec.tau, res.n_units), res.spec.x0)
        self.predict(ring, 0, np.zeros(res.n_inputs), np.zeros(N_COORDS), 0.0, 1.0)

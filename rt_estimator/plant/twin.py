"""The pouch twin: a lumped physical model of a liquid phase-change pouch on its rig.

Three states — Peltier plate temperature, liquid temperature, moles of vapour — driven
by the heater duty; the gas inflates the pouch's film, which saturates; the markers
sit on the film and are seen through the capture model (:mod:`.capture_model`). It is
delayed, thresholded, saturating and hysteretic like the real actuator. The equations,
parameter ranges and what the nominal pouch does are in ``docs/twin.md``.
:class:`Twin` steps one pouch frame by frame (the live publisher); :meth:`Twin.run` and
:func:`simulate_offline` run a whole heater series in one Numba call.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import CENTRE, Truth
from ..core.geometry import PAPER_POUCH, PouchGeometry, volume_per_mm
from ..core.seeds import derive_rng
from . import capture_model as cap
from .capture_model import CaptureParams
from .schedule import Schedule

__all__ = [
    "AUX_HEIGHT",
    "N_AUX",
    "PouchParams",
    "Run",
    "Twin",
    "draw_pouch",
    "load_runs",
    "observe_at",
    "rest_state",
    "save_runs",
    "simulate_offline",
    "step_frame",
    "truth_message",
]

R_GAS = 8.314462618


P_ATM = 101325.0


MOLAR_KG = 0.250


LATENT_J_PER_MOL = 112e3 * MOLAR_KG


LIQUID_G_PER_ML = 1.51


LIQUID_J_PER_KG_K = 1183.0


MAX_SUBSTEP_S = 0.0025
"""Explicit Euler sub-step: the vapour balance is the stiffest part (τ ≈ 10 ms at rest)."""


RANGES: dict[str, tuple[float, float]] = {
    "room_c": (21.0, 24.0),
    "fill_ml": (0.018, 0.022),
    "heater_w": (1.6, 2.0),
    "plate_j_per_k": (0.18, 0.22),
    "plate_loss_w_per_k": (0.022, 0.028),
    "coupling_w_per_k": (0.035, 0.055),
    "film_j_per_k": (0.012, 0.018),
    "pouch_loss_w_per_k": (0.005, 0.007),
    "air_ul": (10.0, 40.0),
    "h_max_mm": (2.7, 3.3),
    "film_kpa": (1.5, 2.5),
    "evaporation": (0.6e-9, 1.6e-9),
    "condensation": (0.3e-9, 0.8e-9),
    "draw_in": (1.0, 1.6),
    "rest_mm": (0.3, 0.8),
}


SLACK_OVER_AIR_UL = (20.0, 40.0)


PLACEMENT_MM = 0.3


POSE_RANGE_MM = 200.0


# The layout of a pouch's parameter vector (PouchParams.vector()): ambient, heater power,
# heat capacities, conductances, amounts, …, then the marker layout, the pose's rotation and
# origin. Public so that plant variants (.variants) build on the same physics.
(TA, PH, CP, GPA, GPL, CL, GLA, NL, NA, VS, DV, PF, GE, GC, HMAX, KV,
 DRAW) = range(17)  # fmt: skip


LAYOUT, ROT, ORIGIN, NPARAM = 17, 32, 41, 44


AUX_HEIGHT, _V, _TPC, _TLC, _VAP = range(5)


N_AUX = 5


class PouchParams(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One pouch on its rig. The defaults are the nominal pouch at the origin, unrotated."""

    room_c: float = 22.0
    fill_ml: float = 0.02
    heater_w: float = 1.8
    """Heat the Peltier plate receives when the heater is fully on."""
    plate_j_per_k: float = 0.20
    plate_loss_w_per_k: float = 0.025
    coupling_w_per_k: float = 0.045
    """Plate → liquid conductance (through the tape and film)."""
    film_j_per_k: float = 0.015
    pouch_loss_w_per_k: float = 0.006
    air_ul: float = 20.0
    """Trapped air, as its volume at rest (room temperature, 1 atm, with saturated vapour)."""
    slack_ul: float = 45.0
    """Gas the flat pouch holds before its film starts to bulge."""
    h_max_mm: float = 3.0
    film_kpa: float = 2.0
    """Film over-pressure at half the maximal bulge."""
    evaporation: float = 1.0e-9
    """g_e, mol/(s·Pa)."""
    condensation: float = 0.5e-9
    """g_c, mol/(s·Pa)."""
    draw_in: float = 1.33
    """Corner draw-in δ = draw_in · h² / b (4/3 for an inextensible circular arc)."""
    rest_mm: float = 0.5
    """Rest height of the centre marker above the corners' plane (``geometry.height``'s rest)."""
    placement_mm: tuple[tuple[float, float], ...] = ((0.0, 0.0),) * 5
    """In-plane error of each marker's placement, (dx, dy) per marker."""
    rotation: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    """Pose in the capture volume: row-major 3×3 rotation, capture = R · local + origin."""
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    geometry: PouchGeometry = PAPER_POUCH

    def __post_init__(self) -> None:
        if not self.slack_ul > self.air_ul > 0:
            raise ValueError("need slack_ul > air_ul > 0: the pouch must be flat at rest")
        if len(self.placement_mm) != 5 or len(self.rotation) != 9:
            raise ValueError("need 5 marker placements and a 9-element rotation")
        if not np.allclose(np.reshape(self.rotation, (3, 3)) @ np.reshape(self.rotation, (3, 3)).T,
                           np.eye(3), atol=1e-6):  # fmt: skip
            raise ValueError("rotation is not orthonormal")

    @classmethod
    def sample(cls, rng: np.random.Generator) -> PouchParams:
        """A pouch drawn from the stated ranges, at a random pose."""
        kw = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in RANGES.items()}
        kw["slack_ul"] = kw["air_ul"] + float(rng.uniform(*SLACK_OVER_AIR_UL))
        placement = rng.uniform(-PLACEMENT_MM, PLACEMENT_MM, (5, 2))
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        rot = [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ]  # fmt: skip
        return cls(
            **kw,
            placement_mm=tuple(tuple(map(float, p)) for p in placement),
            rotation=tuple(map(float, rot)),
            origin_mm=tuple(map(float, rng.uniform(-POSE_RANGE_MM, POSE_RANGE_MM, 3))),
        )

    def vector(self) -> np.ndarray:
        """The parameters in SI, as the kernels take them."""
        t_a = self.room_c + 273.15
        fill_kg = self.fill_ml * LIQUID_G_PER_ML * 1e-3
        p_air = P_ATM - vapour_pressure(t_a)
        kv = volume_per_mm(self.geometry)
        half = self.geometry.b_mm / 2
        layout = np.array([(half, half), (-half, half), (0.0, 0.0), (half, -half), (-half, -half)])
        layout = np.c_[layout + np.array(self.placement_mm), np.zeros(5)]
        layout[CENTRE, 2] = self.rest_mm
        v = np.empty(NPARAM)
        v[:LAYOUT] = (
            t_a,
            self.heater_w,
            self.plate_j_per_k,
            self.plate_loss_w_per_k,
            self.coupling_w_per_k,
            fill_kg * LIQUID_J_PER_KG_K + self.film_j_per_k,
            self.pouch_loss_w_per_k,
            fill_kg / MOLAR_KG,
            p_air * self.air_ul * 1e-9 / (R_GAS * t_a),
            self.slack_ul * 1e-9,
            kv * self.h_max_mm * 1e-9,
            self.film_kpa * 1e3,
            self.evaporation,
            self.condensation,
            self.h_max_mm,
            kv,
            self.draw_in / self.geometry.b_mm,
        )
        v[LAYOUT:ROT] = layout.ravel()
        v[ROT:ORIGIN] = self.rotation
        v[ORIGIN:] = self.origin_mm
        return v


def draw_pouch(seed: int, pouch: str) -> PouchParams:
    """The pouch called ``pouch`` in the world of ``seed``: the same in every process."""
    return PouchParams.sample(derive_rng(seed, "pouch", pouch))


@nb.njit(cache=True)
def vapour_pressure(t: float) -> float:
    return math.exp(22.415 - 3641.9 / t)


@nb.njit(cache=True)
def gas_state(n: float, t: float, p: np.ndarray) -> tuple[float, float, float]:
    """Bulge fraction u, gas volume V (m³) and pressure P (Pa) of n mol of gas at t K."""
    a = n * R_GAS * t
    vs, dv, pf = p[VS], p[DV], p[PF]
    if a <= vs * P_ATM:
        return 0.0, a / P_ATM, P_ATM
    # (vs + u dv)(P_atm (1 − u) + pf u) = a (1 − u): the root in (0, 1), in its stable form.
    alpha = dv * (pf - P_ATM)
    beta = vs * (pf - P_ATM) + dv * P_ATM + a
    gamma = vs * P_ATM - a
    u = -2.0 * gamma / (beta + math.sqrt(max(0.0, beta * beta - 4.0 * alpha * gamma)))
    return u, vs + u * dv, P_ATM + pf * u / (1.0 - u)


@nb.njit(cache=True)
def rest_state(p: np.ndarray, s: np.ndarray) -> None:
    """The state at rest: everything at room temperature, vapour saturated, film flat."""
    t_a = p[TA]
    s[0] = t_a
    s[1] = t_a
    s[2] = p[NA] * vapour_pressure(t_a) / (P_ATM - vapour_pressure(t_a))


@nb.njit(cache=True)
def _integrate(s: np.ndarray, p: np.ndarray, duty: float, dt: float, nsub: int) -> None:
    t_p, t_l, n_v = s[0], s[1], s[2]
    t_a, n_a, n_fill = p[TA], p[NA], p[NL]
    h = dt / nsub
    for _ in range(nsub):
        n = n_a + n_v
        _, _, pressure = gas_state(n, t_l, p)
        drive = vapour_pressure(t_l) - pressure * n_v / n
        if drive > 0.0:
            rate = p[GE] * drive * min(1.0, (n_fill - n_v) / (0.1 * n_fill))
        else:
            rate = p[GC] * drive
        q_pl = p[GPL] * (t_p - t_l)
        t_p += h * (duty * p[PH] - p[GPA] * (t_p - t_a) - q_pl) / p[CP]
        t_l += h * (q_pl - p[GLA] * (t_l - t_a) - LATENT_J_PER_MOL * rate) / p[CL]
        n_v = min(n_fill, max(0.0, n_v + h * rate))
    s[0], s[1], s[2] = t_p, t_l, n_v


_IDENTITY = np.arange(5)
"""The twin's labels: the paper's (a variant may permute them)."""


@nb.njit(cache=True)
def _observe(s: np.ndarray, p: np.ndarray, true: np.ndarray, aux: np.ndarray) -> None:
    """True markers (5, 3) in capture coordinates and the observables of state ``s``."""
    n = p[NA] + s[2]
    u, v, _ = gas_state(n, s[1], p)
    observe_at(s, p, u * p[HMAX], n, v, _IDENTITY, true, aux)


@nb.njit(cache=True)
def observe_at(s, p, h, n, v, labels, true, aux) -> None:
    """The markers of a pouch inflated to ``h`` in capture coordinates, physical marker i as
    ``true[labels[i]]``; and the observables (height, volume, temperatures, vapour) of
    state ``s`` with ``n`` mol of gas in ``v`` m³."""
    d = p[DRAW] * h * h
    for i in range(5):
        x = p[LAYOUT + 3 * i]
        y = p[LAYOUT + 3 * i + 1]
        z = p[LAYOUT + 3 * i + 2]
        if i == CENTRE:
            z += h
        else:
            x -= math.copysign(d, x)
            y -= math.copysign(d, y)
        lab = labels[i]
        for j in range(3):
            r = ROT + 3 * j
            true[lab, j] = p[r] * x + p[r + 1] * y + p[r + 2] * z + p[ORIGIN + j]
    aux[AUX_HEIGHT] = h
    aux[_V] = h * p[KV]
    aux[_TPC] = s[0] - 273.15
    aux[_TLC] = s[1] - 273.15
    aux[_VAP] = v * s[2] / n * 1e9


@nb.njit(cache=True)
def step_frame(p, c, duty, dt, nsub, s, cs, rng, true, noisy, aux) -> int:
    """Capture the pouch now, then integrate one frame period under ``duty``; returns jitter ns."""
    _observe(s, p, true, aux)
    jitter = cap.capture(true, c, cs, rng, noisy)
    _integrate(s, p, duty, dt, nsub)
    return jitter


@nb.njit(cache=True)
def capture_frame(p, c, s, cs, rng, true, noisy, aux) -> int:
    """The first half of :func:`step_frame`: capture the pouch now; returns jitter ns."""
    _observe(s, p, true, aux)
    return cap.capture(true, c, cs, rng, noisy)


@nb.njit(cache=True)
def _run_frames(p, c, heater, dt, nsub, s, cs, rng, noisy, true, aux, jitter) -> None:
    for i in range(heater.shape[0]):
        jitter[i] = step_frame(p, c, heater[i], dt, nsub, s, cs, rng, true[i], noisy[i], aux[i])


@dataclass(frozen=True)
class Run:
    """A simulated run of one pouch, frame by frame (T frames)."""

    t_ns: np.ndarray
    """Capture times (int64): nominal frame times plus the capture jitter."""
    markers: np.ndarray
    """(T, 5, 3) captured markers, mm; NaN where occluded."""
    true_markers: np.ndarray
    """(T, 5, 3) noise-free markers, mm."""
    height_mm: np.ndarray
    volume_ul: np.ndarray
    heater: np.ndarray
    """Duty applied from this frame to the next."""
    plate_c: np.ndarray
    liquid_c: np.ndarray
    vapour_ul: np.ndarray


class Twin:
    """One pouch and its capture, stepped frame by frame or run over a heater series.

    After :meth:`step`, ``markers`` holds the frame just captured and ``true``,
    ``height_mm`` … the noise-free state it was captured from.
    """

    delivered = True
    """Its capture sends every frame (a variant's may not: :class:`.variants.VariantTwin`)."""

    def __init__(
        self,
        params: PouchParams | None = None,
        capture: CaptureParams | None = None,
        *,
        seed: int = 0,
        pouch: str = "",
    ) -> None:
        self.params = params or PouchParams()
        self.capture = capture or CaptureParams()
        self.dt = 1.0 / self.capture.rate_hz
        self._p = self.params.vector()
        self._c = self.capture.vector()
        self._nsub = max(1, math.ceil(self.dt / MAX_SUBSTEP_S))
        self._rng_keys = (seed, zlib.crc32(pouch.encode()))
        self.markers = np.empty((5, 3))
        self.true = np.empty((5, 3))
        self.aux = np.zeros(N_AUX)
        self.reset()

    def set_params(self, params: PouchParams) -> None:
        """Go on with ``params`` from the next frame, the state as it is (a plant that drifts:
        :mod:`.drift`). The trapped air is an amount, not a condition: it stays what it was
        (a warmer room expands it; it does not leak out)."""
        air = self._p[NA]
        self.params = params
        self._p = params.vector()
        self._p[NA] = air

    def reset(self) -> None:
        """Back to rest, and restart the capture's random stream."""
        self._s = np.empty(3)
        rest_state(self._p, self._s)
        self._cs = np.zeros(cap.STATE_SIZE, dtype=np.int64)
        self._rng = cap.new_rng(*self._rng_keys)
        self.frame = 0
        self.jitter_ns = 0

    def step(self, duty: float) -> np.ndarray:
        """Capture one frame, then heat at ``duty`` for one frame period; returns the frame."""
        self.jitter_ns = step_frame(self._p, self._c, float(duty), self.dt, self._nsub, self._s,
                                self._cs, self._rng, self.true, self.markers, self.aux)  # fmt: skip
        self.frame += 1
        return self.markers

    def capture_now(self) -> np.ndarray:
        """:meth:`step` in two halves, the same numbers: capture the frame (this), then
        :meth:`heat`. A live twin publishes in between, so a frame waits for no physics."""
        self.jitter_ns = capture_frame(self._p, self._c, self._s, self._cs, self._rng, self.true,
                                       self.markers, self.aux)  # fmt: skip
        self.frame += 1
        return self.markers

    def heat(self, duty: float) -> None:
        """The second half of :meth:`step`: heat at ``duty`` for one frame period."""
        _integrate(self._s, self._p, float(duty), self.dt, self._nsub)

    def set_room(self, room_c: float) -> None:
        """Change the ambient temperature from now on (a disturbance, for the closed loop)."""
        self._p[TA] = room_c + 273.15

    height_mm = property(lambda self: float(self.aux[AUX_HEIGHT]))
    volume_ul = property(lambda self: float(self.aux[_V]))
    plate_c = property(lambda self: float(self.aux[_TPC]))
    liquid_c = property(lambda self: float(self.aux[_TLC]))
    vapour_ul = property(lambda self: float(self.aux[_VAP]))

    def run(self, heater: np.ndarray, t0_ns: int = 0) -> Run:
        """Continue for ``len(heater)`` frames in one Numba call."""
        heater = np.ascontiguousarray(heater, dtype=np.float64)
        if heater.ndim != 1 or not np.all((heater >= 0) & (heater <= 1)):
            raise ValueError("heater must be a 1-D series of duties in [0, 1]")
        n = heater.shape[0]
        noisy, true = np.empty((n, 5, 3)), np.empty((n, 5, 3))
        aux, jitter = np.empty((n, N_AUX)), np.empty(n, dtype=np.int64)
        _run_frames(self._p, self._c, heater, self.dt, self._nsub, self._s, self._cs, self._rng,
             noisy, true, aux, jitter)  # fmt: skip
        frames = self.frame + np.arange(n)
        self.frame += n
        t_ns = t0_ns + np.round(frames * (1e9 / self.capture.rate_hz)).astype(np.int64) + jitter
        np.maximum(t_ns, 0, out=t_ns)  # a clock started at 0 cannot jitter below it
        a = aux.T
        return Run(t_ns, noisy, true, a[AUX_HEIGHT], a[_V], heater, a[_TPC], a[_TLC], a[_VAP])

    def truth(self, pouch: str, seq: int, t_ns: int, duty: float) -> Truth:
        """The :class:`Truth` message of the frame just captured."""
        return truth_message(pouch, seq, t_ns, self.true, duty, *self.aux.tolist())


def truth_message(pouch, seq, t_ns, markers, heater, height, vol, plate, liquid, vapour) -> Truth:
    return Truth(
        pouch=pouch,
        seq=seq,
        t_ns=t_ns,
        markers=[tuple(m) for m in markers.tolist()],
        height_mm=height,
        volume_ul=vol,
        heater=heater,
        plate_c=plate,
        liquid_c=liquid,
        vapour_ul=vapour,
    )


def simulate_offline(
    params: PouchParams,
    heater: np.ndarray | Schedule,
    *,
    capture: CaptureParams | None = None,
    seed: int = 0,
    pouch: str = "",
    t0_ns: int = 0,
) -> Run:
    """Run one pouch from rest through a schedule, or a heater series (one duty per frame)."""
    twin = Twin(params, capture, seed=seed, pouch=pouch)
    if isinstance(heater, Schedule):
        heater = heater.heater(twin.capture.rate_hz)
    return twin.run(heater, t0_ns)


def save_runs(path: str | Path, runs: dict[str, Run]) -> None:
    """Runs of several pouches in one ``.npz`` (keys ``<pouch>.<field>``; no pickle)."""
    arrays = {f"{p}.{f.name}": getattr(r, f.name) for p, r in runs.items() for f in fields(Run)}
    np.savez_compressed(path, pouches=np.array(list(runs)), **arrays)


def load_runs(path: str | Path) -> dict[str, Run]:
    with np.load(path, allow_pickle=False) as z:
        if "pouches" not in z:
            raise ValueError(f"{path}: not a twin run file (no 'pouches' entry)")
        return {
            str(p): Run(**{f.name: z[f"{p}.{f.name}"] for f in fields(Run)}) for p in z["pouches"]
        }

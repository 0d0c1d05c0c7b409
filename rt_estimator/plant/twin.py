"""The pouch twin: a lumped physical model of a liquid phase-change pouch on its rig.

Stands in for the real rig (DESIGN §7) in the demo, the tests and the benchmarks.
One pouch is three states — the Peltier plate temperature T_p, the liquid (and
film) temperature T_l, and the moles of vapour n_v — driven by the heater duty
d ∈ [0, 1]. SI units inside, mm / µL / °C at the edges.

Thermal (the four Peltier elements lumped into one plate)::

    C_p dT_p/dt = d·P_h − G_pa (T_p − T_a) − G_pl (T_p − T_l)
    C_l dT_l/dt = G_pl (T_p − T_l) − G_la (T_l − T_a) − L·ṅ_v
    C_l = m_liquid · 1183 J/(kg·K) + C_film,   m_liquid = 1.51 g/mL · fill

Phase change (Novec 7100 class: 250 g/mol, L = 112 kJ/kg = 28 kJ/mol, boils at
61 °C under 1 atm), rate-limited in both directions::

    P_sat(T) = exp(22.415 − 3641.9 / T)                         [Pa, T in K]
    p_v      = P · n_v / (n_v + n_a)                            vapour partial pressure
    ṅ_v      = g_e (P_sat − p_v) · min(1, n_liquid / (0.1 n_fill))   if P_sat > p_v
             = g_c (P_sat − p_v)                                    otherwise

Gas and film. Vapour and the trapped air n_a fill a volume V = (n_v + n_a) R T_l / P.
The flat pouch holds up to V_s (its slack) at atmospheric pressure; beyond it the
inextensible film bulges, and its tension saturates the bulge at ΔV_max::

    V ≤ V_s:  P = P_atm,                  h = 0
    V > V_s:  V = V_s + u ΔV_max,  P = P_atm + P_f · u / (1 − u),   h = u · h_max

(a quadratic in u, solved in closed form), with ΔV_max = (dV/dh) · h_max from
the project's geometry (Eq. 7), so the inflated gas volume *is* the volume that
``geometry.volume`` gives for the centre height h.

Markers (paper order: 2 centre; 1, 0, 3, 4 corners clockwise from above). In the
pouch frame the corners sit at (±b/2, ±b/2, 0) plus a placement error, and are
drawn in by δ = k_in h² / b along x and y as the film bulges; the centre marker
sits at z = z_0 + h, z_0 being its rest height above the corners. The pouch is
placed at a rigid pose (rotation R, origin o) in the capture volume: x = R x_local + o.
The corners stay coplanar, so ``geometry.height(markers, z_0)`` is exactly h.

Why this is hard to estimate (and realistic): nothing happens until the liquid
nears its boiling point (the trapped air only swells a little before), so short
pulses do nothing and inflation starts seconds after the heater; the plate keeps
evaporating liquid after the heater goes off; deflation is limited by how fast
condensation heat leaves the pouch, not by the heater, so it is a different
curve; the film saturates the height; and the heat left in the plate and liquid
from earlier cycles makes the same t_on inflate differently.

Units: T in K, heat capacities C in J/K, conductances G in W/K, P_h in W, n in
mol, g in mol/(s·Pa), V in m³, P in Pa. Per-pouch variation (``PouchParams.sample``,
uniform in these ranges, seeded; ``RANGES``)::

    room_c              21 – 24 °C        fill_ml             0.018 – 0.022 mL
    heater_w (P_h)      1.6 – 2.0 W       plate_j_per_k (C_p) 0.18 – 0.22
    plate_loss_w_per_k  0.022 – 0.028     coupling_w_per_k    0.035 – 0.055 (G_pl)
    film_j_per_k        0.012 – 0.018     pouch_loss_w_per_k  0.005 – 0.007 (G_la)
    air_ul              10 – 40 µL        slack_ul − air_ul   20 – 40 µL
    h_max_mm            2.7 – 3.3 mm      film_kpa (P_f)      1.5 – 2.5 kPa
    evaporation (g_e)   0.6 – 1.6 nmol/(s·Pa)   condensation (g_c) 0.3 – 0.8 nmol/(s·Pa)
    draw_in (k_in)      1.0 – 1.6         rest_mm (z_0)       0.3 – 0.8 mm
    marker placement    ±0.3 mm in-plane  pose: uniform random rotation, origin ±200 mm

What the nominal pouch does (``bench/bench_twin.py`` measures it): from rest, no
inflation for t_on ≤ 8 s; onset ≈ 9 s after the heater comes on (≈ 5–7 s when
earlier cycles left it warm); 0.1 / 0.65 / 1.6 / 2.4 mm after 10 / 15 / 20 / 25 s
pulses, saturation near 2.8 mm beyond ≈ 30 s; the height peaks up to ≈ 1 s after
the heater goes off; rise 10–90 % in 3–14 s, fall 90–10 % in 2–6.5 s; flat again
4–12 s after the heater goes off. Time step: explicit Euler, 4 sub-steps per frame.

Two ways to run it: :class:`Twin` steps one pouch frame by frame (the live
publisher, ``twin_live``), :meth:`Twin.run` / :func:`simulate_offline` run a
whole heater series in one Numba call, and :func:`make_dataset` fills a
paper-shaped array with many experiments in parallel.
"""

from __future__ import annotations

import argparse
import math
import time
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import msgspec
import numba as nb
import numpy as np

from . import capture as cap
from .actuator import (
    Actuator,
    DecisionSource,
    Schedule,
    ScheduleSource,
    derive_rng,
    schedule_from_args,
)
from .capture import CaptureParams, marker_frame
from .geometry import PAPER_POUCH, PouchGeometry, volume_per_mm
from .messages import CENTRE, HeaterCommand, Truth, encode

__all__ = [
    "PAPER_DROPPED",
    "DatasetInfo",
    "PouchParams",
    "Run",
    "Twin",
    "draw_pouch",
    "load_runs",
    "make_dataset",
    "mislabelled_experiments",
    "record_offline",
    "save_runs",
    "simulate_offline",
]

R_GAS = 8.314462618
P_ATM = 101325.0
MOLAR_KG = 0.250
LATENT_J_PER_MOL = 112e3 * MOLAR_KG
LIQUID_G_PER_ML = 1.51
LIQUID_J_PER_KG_K = 1183.0
MAX_SUBSTEP_S = 0.0025
"""Explicit Euler sub-step: the vapour balance is the stiffest part (τ ≈ 10 ms at rest)."""

PAPER_DROPPED = (28, 29, 30, 31, 97, 98, 99, 135, 144, 198, 328, 369, 408, 409, 410, 411, 412)
"""Experiments the paper's protocol drops (DESIGN §6): the mislabelled ones in a 416 data set."""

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

# Layout of the parameter vector the kernels take (PouchParams.vector).
(_TA, _PH, _CP, _GPA, _GPL, _CL, _GLA, _NL, _NA, _VS, _DV, _PF, _GE, _GC, _HMAX, _KV,
 _DRAW) = range(17)  # fmt: skip
_LAYOUT, _ROT, _ORIGIN, _NPARAM = 17, 32, 41, 44
# Per-frame observables (Twin.aux, Run columns).
_H, _V, _TPC, _TLC, _VAP = range(5)
_NAUX = 5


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
        p_air = P_ATM - _psat(t_a)
        kv = volume_per_mm(self.geometry)
        half = self.geometry.b_mm / 2
        layout = np.array([(half, half), (-half, half), (0.0, 0.0), (half, -half), (-half, -half)])
        layout = np.c_[layout + np.array(self.placement_mm), np.zeros(5)]
        layout[CENTRE, 2] = self.rest_mm
        v = np.empty(_NPARAM)
        v[:_LAYOUT] = (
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
        v[_LAYOUT:_ROT] = layout.ravel()
        v[_ROT:_ORIGIN] = self.rotation
        v[_ORIGIN:] = self.origin_mm
        return v


def draw_pouch(seed: int, pouch: str) -> PouchParams:
    """The pouch called ``pouch`` in the world of ``seed``: the same in every process."""
    return PouchParams.sample(derive_rng(seed, "pouch", pouch))


# ---------------------------------------------------------------- kernels


@nb.njit(cache=True)
def _psat(t: float) -> float:
    return math.exp(22.415 - 3641.9 / t)


@nb.njit(cache=True)
def _gas(n: float, t: float, p: np.ndarray) -> tuple[float, float, float]:
    """Bulge fraction u, gas volume V (m³) and pressure P (Pa) of n mol of gas at t K."""
    a = n * R_GAS * t
    vs, dv, pf = p[_VS], p[_DV], p[_PF]
    if a <= vs * P_ATM:
        return 0.0, a / P_ATM, P_ATM
    # (vs + u dv)(P_atm (1 − u) + pf u) = a (1 − u): the root in (0, 1), in its stable form.
    alpha = dv * (pf - P_ATM)
    beta = vs * (pf - P_ATM) + dv * P_ATM + a
    gamma = vs * P_ATM - a
    u = -2.0 * gamma / (beta + math.sqrt(max(0.0, beta * beta - 4.0 * alpha * gamma)))
    return u, vs + u * dv, P_ATM + pf * u / (1.0 - u)


@nb.njit(cache=True)
def _rest(p: np.ndarray, s: np.ndarray) -> None:
    """The state at rest: everything at room temperature, vapour saturated, film flat."""
    t_a = p[_TA]
    s[0] = t_a
    s[1] = t_a
    s[2] = p[_NA] * _psat(t_a) / (P_ATM - _psat(t_a))


@nb.njit(cache=True)
def _advance(s: np.ndarray, p: np.ndarray, duty: float, dt: float, nsub: int) -> None:
    t_p, t_l, n_v = s[0], s[1], s[2]
    t_a, n_a, n_fill = p[_TA], p[_NA], p[_NL]
    h = dt / nsub
    for _ in range(nsub):
        n = n_a + n_v
        _, _, pressure = _gas(n, t_l, p)
        drive = _psat(t_l) - pressure * n_v / n
        if drive > 0.0:
            rate = p[_GE] * drive * min(1.0, (n_fill - n_v) / (0.1 * n_fill))
        else:
            rate = p[_GC] * drive
        q_pl = p[_GPL] * (t_p - t_l)
        t_p += h * (duty * p[_PH] - p[_GPA] * (t_p - t_a) - q_pl) / p[_CP]
        t_l += h * (q_pl - p[_GLA] * (t_l - t_a) - LATENT_J_PER_MOL * rate) / p[_CL]
        n_v = min(n_fill, max(0.0, n_v + h * rate))
    s[0], s[1], s[2] = t_p, t_l, n_v


@nb.njit(cache=True)
def _observe(s: np.ndarray, p: np.ndarray, true: np.ndarray, aux: np.ndarray) -> None:
    """True markers (5, 3) in capture coordinates and the observables of state ``s``."""
    n = p[_NA] + s[2]
    u, v, _ = _gas(n, s[1], p)
    h = u * p[_HMAX]
    d = p[_DRAW] * h * h
    for i in range(5):
        x = p[_LAYOUT + 3 * i]
        y = p[_LAYOUT + 3 * i + 1]
        z = p[_LAYOUT + 3 * i + 2]
        if i == CENTRE:
            z += h
        else:
            x -= math.copysign(d, x)
            y -= math.copysign(d, y)
        for j in range(3):
            r = _ROT + 3 * j
            true[i, j] = p[r] * x + p[r + 1] * y + p[r + 2] * z + p[_ORIGIN + j]
    aux[_H] = h
    aux[_V] = h * p[_KV]
    aux[_TPC] = s[0] - 273.15
    aux[_TLC] = s[1] - 273.15
    aux[_VAP] = v * s[2] / n * 1e9


@nb.njit(cache=True)
def _frame(p, c, duty, dt, nsub, s, cs, rng, true, noisy, aux) -> int:
    """Capture the pouch now, then integrate one frame period under ``duty``; returns jitter ns."""
    _observe(s, p, true, aux)
    jitter = cap.capture(true, c, cs, rng, noisy)
    _advance(s, p, duty, dt, nsub)
    return jitter


@nb.njit(cache=True)
def _run(p, c, heater, dt, nsub, s, cs, rng, noisy, true, aux, jitter) -> None:
    for i in range(heater.shape[0]):
        jitter[i] = _frame(p, c, heater[i], dt, nsub, s, cs, rng, true[i], noisy[i], aux[i])


# ---------------------------------------------------------------- one pouch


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
        self.aux = np.zeros(_NAUX)
        self.reset()

    def reset(self) -> None:
        """Back to rest, and restart the capture's random stream."""
        self._s = np.empty(3)
        _rest(self._p, self._s)
        self._cs = np.zeros(cap.STATE_SIZE, dtype=np.int64)
        self._rng = cap.new_rng(*self._rng_keys)
        self.frame = 0
        self.jitter_ns = 0

    def step(self, duty: float) -> np.ndarray:
        """Capture one frame, then heat at ``duty`` for one frame period; returns the frame."""
        self.jitter_ns = _frame(self._p, self._c, float(duty), self.dt, self._nsub, self._s,
                                self._cs, self._rng, self.true, self.markers, self.aux)  # fmt: skip
        self.frame += 1
        return self.markers

    height_mm = property(lambda self: float(self.aux[_H]))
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
        aux, jitter = np.empty((n, _NAUX)), np.empty(n, dtype=np.int64)
        _run(self._p, self._c, heater, self.dt, self._nsub, self._s, self._cs, self._rng,
             noisy, true, aux, jitter)  # fmt: skip
        frames = self.frame + np.arange(n)
        self.frame += n
        t_ns = t0_ns + np.round(frames * (1e9 / self.capture.rate_hz)).astype(np.int64) + jitter
        np.maximum(t_ns, 0, out=t_ns)  # a clock started at 0 cannot jitter below it
        a = aux.T
        return Run(t_ns, noisy, true, a[_H], a[_V], heater, a[_TPC], a[_TLC], a[_VAP])

    def truth(self, pouch: str, seq: int, t_ns: int, duty: float) -> Truth:
        """The :class:`Truth` message of the frame just captured."""
        return _truth(pouch, seq, t_ns, self.true, duty, *self.aux.tolist())


def _truth(pouch, seq, t_ns, markers, heater, height, vol, plate, liquid, vapour) -> Truth:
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


# ---------------------------------------------------------------- paper-shaped data set


class DatasetInfo(msgspec.Struct, kw_only=True):
    """What is in a data set file; written beside it as ``<name>.json``."""

    shape: tuple[int, int, int]
    dtype: str
    columns: list[str]
    rate_hz: float
    seed: int
    t_on_s: list[float]
    t_off_s: list[float]
    repeats: int
    pause_s: float
    duration_s: list[float]
    """Real duration of each experiment, before resampling to the fixed length."""
    pouch: list[int]
    """Index (into ``pouches``) of the pouch each experiment ran on, back to back."""
    mislabelled: list[int]
    """Experiments with two corner labels swapped from some frame on (the paper drops them)."""
    pouches: list[PouchParams]
    capture: CaptureParams
    truth: str | None = None
    """File with the true centre heights (E, F), float32, if written."""


COLUMNS = [f"m{m}{ax}" for m in range(5) for ax in "xyz"] + ["heater"]


@nb.njit(parallel=True, cache=True)
def _dataset(P, c, chains, heater, offsets, swap_from, swap_a, swap_b, dt, nsub, seeds, out, hts):
    n_frames = out.shape[1]
    for k in nb.prange(P.shape[0]):
        p = P[k]
        s = np.empty(3)
        _rest(p, s)
        cs = np.zeros(cap.STATE_SIZE, dtype=np.int64)
        rng = seeds[k : k + 1].copy()
        longest = 0
        for e in range(chains[k], chains[k + 1]):
            longest = max(longest, offsets[e + 1] - offsets[e])
        noisy = np.empty((longest, 5, 3))
        hbuf = np.empty(longest)
        true = np.empty((5, 3))
        aux = np.empty(_NAUX)
        for e in range(chains[k], chains[k + 1]):
            n = offsets[e + 1] - offsets[e]
            duty = heater[offsets[e] : offsets[e + 1]]
            for i in range(n):
                _frame(p, c, duty[i], dt, nsub, s, cs, rng, true, noisy[i], aux)
                hbuf[i] = aux[_H]
            if swap_from[e] >= 0:
                for i in range(swap_from[e], n):
                    for j in range(3):
                        a, b = noisy[i, swap_a[e], j], noisy[i, swap_b[e], j]
                        noisy[i, swap_a[e], j], noisy[i, swap_b[e], j] = b, a
            # Resample to the fixed length, as the paper did: linear (NaN spreads to its
            # neighbours), the heater by nearest frame so it stays on/off.
            for f in range(n_frames):
                x = f * (n - 1) / (n_frames - 1)
                i0 = min(int(x), n - 1)
                i1 = min(i0 + 1, n - 1)
                w = x - i0
                for m in range(5):
                    for j in range(3):
                        v = noisy[i0, m, j]
                        if w > 0.0:
                            v = (1.0 - w) * v + w * noisy[i1, m, j]
                        out[e, f, 3 * m + j] = v
                out[e, f, 15] = duty[i1 if w >= 0.5 else i0]
                if hts.shape[0] > 0:
                    hts[e, f] = hbuf[i0] if w == 0.0 else (1.0 - w) * hbuf[i0] + w * hbuf[i1]


def mislabelled_experiments(experiments: int, rng: np.random.Generator) -> list[int]:
    """Which experiments get a labelling error: the paper's 17 in a 416 set, else ≈ 4 %."""
    if experiments == len(PAPER_DROPPED) + 399:
        return list(PAPER_DROPPED)
    n = max(1, round(0.04 * experiments))
    return sorted(int(e) for e in rng.choice(experiments, n, replace=False))


def make_dataset(
    path: str | Path,
    *,
    experiments: int = 416,
    frames: int = 19588,
    seed: int = 0,
    pouches: int = 8,
    capture: CaptureParams | None = None,
    truth_path: str | Path | None = None,
) -> DatasetInfo:
    """Write a paper-shaped data set (experiments, frames, 16) of float32 to ``path`` (.npy).

    Each experiment is one (t_on, t_off) pair of the paper's grid (distinct pairs while
    there are enough), repeated 5 times, then the 7.5 s pause, simulated at 120 Hz for
    its real duration and resampled to ``frames``. Experiments run back to back on
    ``pouches`` pouches (contiguous blocks), so each starts from what the previous one
    left. Columns: the 15 coordinates (marker 0 x, y, z, …, marker 4) then the heater.
    Occluded markers are NaN; the mislabelled experiments are listed in the sidecar.
    """
    path = Path(path)
    capture = capture or CaptureParams()
    if experiments < 1 or frames < 2 or not 1 <= pouches <= experiments:
        raise ValueError("need experiments >= 1, frames >= 2 and 1 <= pouches <= experiments")
    rng = derive_rng(seed, "dataset")
    grid = [(float(a), float(b)) for a in range(1, 41) for b in range(5, 16)]
    picks = (rng.permutation(len(grid))[:experiments] if experiments <= len(grid)
             else rng.integers(0, len(grid), experiments))  # fmt: skip
    pairs = [grid[i] for i in picks]
    schedules = [Schedule(pairs=(pr,), source="schedule") for pr in pairs]
    series = [s.heater(capture.rate_hz) for s in schedules]
    offsets = np.r_[0, np.cumsum([len(h) for h in series])].astype(np.int64)
    chains = np.round(np.linspace(0, experiments, pouches + 1)).astype(np.int64)
    params = [draw_pouch(seed, f"dataset-{k}") for k in range(pouches)]
    bad = mislabelled_experiments(experiments, rng)
    swap_from = np.full(experiments, -1, dtype=np.int64)
    swap_a, swap_b = np.zeros(experiments, np.int64), np.zeros(experiments, np.int64)
    for e in bad:
        swap_from[e] = rng.integers(0, len(series[e]) // 2)
        swap_a[e], swap_b[e] = rng.choice([1, 0, 3, 4], 2, replace=False)
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32,
                                    shape=(experiments, frames, 16))  # fmt: skip
    hts = (np.lib.format.open_memmap(truth_path, mode="w+", dtype=np.float32,
                                     shape=(experiments, frames))
           if truth_path else np.empty((0, frames), np.float32))  # fmt: skip
    seeds = np.concatenate([cap.new_rng(seed, zlib.crc32(b"dataset"), k) for k in range(pouches)])
    dt = 1.0 / capture.rate_hz
    _dataset(np.stack([p.vector() for p in params]), capture.vector(), chains,
             np.concatenate(series), offsets, swap_from, swap_a, swap_b, dt,
             max(1, math.ceil(dt / MAX_SUBSTEP_S)), seeds, out, hts)  # fmt: skip
    out.flush()
    del out
    if truth_path:
        hts.flush()
    info = DatasetInfo(
        shape=(experiments, frames, 16),
        dtype="float32",
        columns=COLUMNS,
        rate_hz=capture.rate_hz,
        seed=seed,
        t_on_s=[a for a, _ in pairs],
        t_off_s=[b for _, b in pairs],
        repeats=schedules[0].repeats,
        pause_s=schedules[0].pause_s,
        duration_s=[s.duration_s for s in schedules],
        pouch=[int(np.searchsorted(chains, e, side="right") - 1) for e in range(experiments)],
        mislabelled=[int(e) for e in bad],
        pouches=params,
        capture=capture,
        truth=str(truth_path) if truth_path else None,
    )
    path.with_suffix(".json").write_bytes(msgspec.json.format(msgspec.json.encode(info)))
    return info


# ---------------------------------------------------------------- offline recording


def _commands(actuator: Actuator, duration_s: float) -> list[HeaterCommand]:
    """What the actuator would publish over ``duration_s``, in simulated time."""
    out, t = [], 0.0
    while t < duration_s and not actuator.finished:
        out += actuator.poll(t)
        t = actuator.next_due(t)
    return [*out, actuator.stop(min(t, duration_s))]


def record_offline(
    path: str | Path,
    pouches: list[str],
    duration_s: float,
    *,
    seed: int = 0,
    schedules: dict[str, Schedule | DecisionSource] | None = None,
    capture: CaptureParams | None = None,
    truth: bool = True,
    t0_ns: int | None = None,
) -> dict[str, Run]:
    """Simulate a schedule run of ``pouches`` and record it as the live system would.

    Each pouch follows its schedule, or any decision source (e.g. random duty levels to
    train a model for control). The heater follows the commands the actuator would
    publish (heartbeats and safety included); ``.mcap`` gets markers, heater (and truth)
    on their key expressions with log time = capture time; ``.npz`` gets the arrays
    (:func:`save_runs`).
    """
    from .bus import key

    path = Path(path)
    if path.suffix not in (".mcap", ".npz"):
        raise ValueError(f"{path}: write a .mcap recording or a .npz of arrays")
    t0_ns = time.time_ns() if t0_ns is None else t0_ns
    capture = capture or CaptureParams()
    n = round(duration_s * capture.rate_hz)
    runs, cmds = {}, {}
    for p in pouches:
        sched = (schedules or {}).get(p) or Schedule.random(seed, p)
        source = ScheduleSource(sched) if isinstance(sched, Schedule) else sched
        cmds[p] = _commands(Actuator(p, source, t0_ns=t0_ns), duration_s)
        t_cmd = np.array([c.t_ns for c in cmds[p]])
        duty = np.array([c.duty if c.on else 0.0 for c in cmds[p]])
        frame_ns = t0_ns + np.round(np.arange(n) * (1e9 / capture.rate_hz)).astype(np.int64)
        heater = duty[np.searchsorted(t_cmd, frame_ns, side="right") - 1]
        runs[p] = simulate_offline(draw_pouch(seed, p), heater, capture=capture, seed=seed,
                                   pouch=p, t0_ns=t0_ns)  # fmt: skip
    if path.suffix == ".npz":
        save_runs(path, runs)
        return runs
    from .recorder import RecordingWriter

    events = []  # (log time, order, pouch, kind, index): heater first at equal times
    for p in pouches:
        events += [(c.t_ns, 0, p, "heater", i) for i, c in enumerate(cmds[p])]
        events += [(int(t), 1, p, "markers", i) for i, t in enumerate(runs[p].t_ns)]
    events.sort()
    meta = {
        "source": "twin",
        "seed": str(seed),
        "pouches": ",".join(pouches),
        "duration_s": str(duration_s),
        "capture": msgspec.json.encode(capture).decode(),
    }
    keys = {(p, t): key(p, t) for p in pouches for t in ("heater", "markers", "truth")}
    with RecordingWriter(path, metadata=meta) as w:
        for t_ns, _, p, kind, i in events:
            if kind == "heater":
                w.write(keys[p, kind], encode(cmds[p][i]), t_ns)
                continue
            r = runs[p]
            w.write(keys[p, kind], encode(marker_frame(p, i, t_ns, r.markers[i])), t_ns)
            if truth:
                row = (r.height_mm[i], r.volume_ul[i], r.plate_c[i], r.liquid_c[i], r.vapour_ul[i])
                truth_i = _truth(
                    p, i, t_ns, r.true_markers[i], float(r.heater[i]), *map(float, row)
                )
                w.write(keys[p, "truth"], encode(truth_i), t_ns)
    return runs


def main_offline(args: argparse.Namespace) -> int:
    """``rt-estimator simulate --offline``: a schedule run, as fast as the CPU allows."""
    start = time.perf_counter()
    runs = record_offline(
        args.output,
        args.pouch,
        args.duration,
        seed=args.seed,
        schedules={p: schedule_from_args(args, p) for p in args.pouch},
        capture=cap.capture_from_args(args),
        t0_ns=args.start_ns,
    )
    frames = sum(len(r.t_ns) for r in runs.values())
    print(f"{args.output}: {len(runs)} pouches, {frames} frames, {args.duration:g} s simulated "
          f"in {time.perf_counter() - start:.1f} s")  # fmt: skip
    return 0


def main_dataset(args: argparse.Namespace) -> int:
    """``rt-estimator dataset``: a paper-shaped data set."""
    start = time.perf_counter()
    info = make_dataset(
        args.output,
        experiments=args.experiments,
        frames=args.frames,
        seed=args.seed,
        pouches=args.pouches,
        capture=cap.capture_from_args(args),
        truth_path=args.truth,
    )
    took = time.perf_counter() - start
    print(f"{args.output}: {info.shape} {info.dtype} in {took:.1f} s; "
          f"mislabelled {info.mislabelled}; see {args.output.with_suffix('.json')}")  # fmt: skip
    return 0

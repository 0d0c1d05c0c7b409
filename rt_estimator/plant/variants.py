"""Twin variants that differ in structure: other physics, capture, labelling and axes.

The twin (:mod:`rt_estimator.twin`) is one plant. A model — or a default search, or a
sign convention — that is only ever tried on it can be right for the twin and wrong
for a rig. Each variant here changes one *mechanism*, not a parameter range, and
records an MCAP file exactly as :func:`.twin.record_offline` does (markers, heater
commands and truth on their key expressions, log time = capture time), so
``train`` and ``evaluate`` read it unchanged. Truth is in the variant's own terms:
the true centre height, positive on inflation, and the true markers under the
variant's labels.

**Physics** (new kernels; the twin's gas law, vapour pressure and rest state reused):

- ``superheat`` — two thermal masses and a nucleation threshold. The heater warms
  the plate, the plate a heat spreader (tape, adhesive: C_m, G_pm), the spreader
  the liquid (G_ml): one more lag. Until bubbles nucleate the liquid only evaporates
  through its surface (a fraction g_s of g_e), so it superheats ΔT_sh past its
  boiling point at the pouch's pressure before it boils, then flashes: a delayed,
  abrupt onset. Boiling stops once the liquid is ΔT_q below its boiling point
  (a latch: threshold up, another down)::

      C_p dT_p/dt = d·P_h − G_pa (T_p − T_a) − G_pm (T_p − T_m)
      C_m dT_m/dt = G_pm (T_p − T_m) − G_ml (T_m − T_l) − G_ma (T_m − T_a)
      C_l dT_l/dt = G_ml (T_m − T_l) − G_la (T_l − T_a) − L ṅ_v
      nucleated ← T_l > T_b(P) + ΔT_sh;   quenched ← T_l < T_b(P) − ΔT_q
      ṅ_v = (nucleated ? g_e : g_s g_e) (P_sat − p_v) …        (condensation as the twin)

- ``film`` — rate-independent hysteresis of the film: a Prandtl–Ishlinskii sum of
  play operators between the gas's elastic bulge x = u·h_max and the centre height,
  each with a band that grows with the bulge and vanishes when flat (so the pouch
  still comes back to rest)::

      r_k(x) = ρ_k x + a_k min(1, x / x_0),   y_k ← clip(y_k, x − r_k(x), x + r_k(x)) ≥ 0
      h = (1 − Σ w_k) x + Σ w_k y_k          (k = 1…3; ρ_k = ρ k/3, a_k = a k/3)

  It rises late and falls late: a stiction band in height against gas volume.
- ``superheat+film`` — both.

**Capture** ``rough`` (a new kernel; the twin's generator and label swaps): Student-t
noise (ν = 3, same standard deviation), a slow common-mode drift of the whole
marker set (AR(1), as a camera that warms up or a table that moves), one-marker
outlier spikes of 3–20 mm for 1–3 frames (reflections, ghost markers), bursts of
whole frames that never arrive (1–40 frames: some longer than the estimator's gap),
and AR(1)-correlated timestamp jitter; occlusions and corner swaps as the twin.
``precise``: a well-calibrated capture (0.05 mm), where the noise floor no longer hides
what the pouch does within a second (against the measured heights, persistence is then
far from the floor at 1 s: the ratios to persistence mean something there).

**Labels**: ``paper`` (corners 1, 0, 3, 4 clockwise seen from the inflated side),
``mirrored`` (the mirror image: counter-clockwise), ``rotated`` (the paper's order
started one corner on), ``mirrored-rotated``.

**Axes / pose**: ``random`` (the twin's uniform rotation), ``z-up`` (flat on a table,
Z up, ±5° of tilt, any yaw), ``y-up`` (the same in Motive's Y-up frame), ``upside-down``
(hanging under a plate, its film facing −Z), ``on-side`` (on a gripper finger: film
facing sideways), ``left-handed`` (a left-handed capture frame: a reflection, which
reverses every winding). ``rest_mm`` may also change the centre marker's rest height
above the corners (on a finger the corner markers sit on the tape: near zero, either
sign).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Literal

import msgspec
import numba as nb
import numpy as np

from ..bus.messages import Truth
from ..core.seeds import derive_rng
from . import capture_model as cap
from .capture_model import CaptureParams
from .twin import (
    CL,
    CP,
    GC,
    GE,
    GLA,
    GPA,
    GPL,
    HMAX,
    LATENT_J_PER_MOL,
    MAX_SUBSTEP_S,
    NA,
    NL,
    PH,
    TA,
    PouchParams,
    Run,
    draw_pouch,
    gas_state,
    observe_at,
    rest_state,
    truth_message,
    vapour_pressure,
)

__all__ = [
    "LABELS",
    "POSES",
    "VARIANTS",
    "RoughCapture",
    "Variant",
    "VariantRun",
    "VariantTwin",
    "draw_variant_pouch",
    "label_permutation",
    "pose_rotation",
    "simulate_variant",
]

Physics = Literal["twin", "superheat", "film", "superheat+film"]
Labels = Literal["paper", "mirrored", "rotated", "mirrored-rotated"]
Pose = Literal["random", "z-up", "y-up", "upside-down", "on-side", "left-handed"]
PHYSICS: tuple[str, ...] = ("twin", "superheat", "film", "superheat+film")
LABELS: tuple[str, ...] = ("paper", "mirrored", "rotated", "mirrored-rotated")
POSES: tuple[str, ...] = ("random", "z-up", "y-up", "upside-down", "on-side", "left-handed")


class RoughCapture(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """What the ``rough`` capture adds to the twin's (:class:`.capture.CaptureParams`)."""

    dof: float = 3.0
    """Student-t degrees of freedom of the noise (> 2; its standard deviation is the twin's)."""
    drift_mm: float = 0.3
    """Standard deviation of the common-mode drift, per axis."""
    drift_s: float = 10.0
    """… and its correlation time."""
    spike_rate_hz: float = 0.02
    """Per marker: outlier spikes per second."""
    spike_mm: tuple[float, float] = (3.0, 20.0)
    spike_frames: tuple[int, int] = (1, 3)
    burst_rate_hz: float = 0.03
    """Per pouch: bursts of frames that never arrive, per second."""
    burst_frames: tuple[int, int] = (1, 40)
    jitter_corr: float = 0.9
    """Frame-to-frame correlation of the timestamp jitter (AR(1))."""

    def vector(self, rate_hz: float) -> np.ndarray:
        return np.array([
            self.dof, self.drift_mm, math.exp(-1.0 / (self.drift_s * rate_hz)),
            self.spike_rate_hz / rate_hz, *self.spike_mm, *self.spike_frames,
            self.burst_rate_hz / rate_hz, *self.burst_frames, self.jitter_corr,
        ])  # fmt: skip


class Variant(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """One plant: its physics, capture, labelling and pose (see the module docstring)."""

    name: str
    about: str = ""
    physics: Physics = "twin"
    capture: Literal["twin", "rough"] = "twin"
    labels: Labels = "paper"
    pose: Pose = "random"
    rest_mm: tuple[float, float] | None = None
    """Range of the centre marker's rest height above the corners (None: the twin's)."""
    rough: RoughCapture = RoughCapture()
    noise_mm: float | None = None
    """Capture noise per axis instead of the capture's own (None: as given)."""
    h_max_mm: tuple[float, float] | None = None
    """Range of the largest bulge of the film (None: the twin's, 2.7–3.3 mm)."""
    warm_s: float = 0.0
    """Heated at full power this long before the first frame: the pouch starts inflated."""


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant(name="twin", about="the twin as it is (reference)"),
        Variant(name="superheat", physics="superheat",
                about="two thermal masses, boiling only past a nucleation superheat"),
        Variant(name="film", physics="film", about="play-type (Prandtl-Ishlinskii) film"),
        Variant(name="rough", capture="rough",
                about="heavy-tailed noise, drift, outlier spikes, frame bursts, correlated jitter"),
        Variant(name="mirrored", labels="mirrored", about="corners labelled counter-clockwise"),
        Variant(name="rotated", labels="rotated", pose="z-up",
                about="corner labels started one corner on"),
        Variant(name="y-up", pose="y-up", about="Motive's Y-up capture frame"),
        Variant(name="upside-down", pose="upside-down", about="hanging, film facing down"),
        Variant(name="on-side", pose="on-side", rest_mm=(-0.3, 0.3),
                about="on a gripper finger: film facing sideways, corners on the tape"),
        Variant(name="left-handed", pose="left-handed", about="a left-handed capture frame"),
        Variant(name="issue-16", physics="superheat+film", labels="mirrored", pose="y-up",
                about="other physics and the mirror-image labelling (issue 16)"),
        Variant(name="precise", noise_mm=0.05,
                about="a well-calibrated capture (0.05 mm): the noise floor no longer hides "
                      "what happens in a second"),
        Variant(name="flat", labels="mirrored", rest_mm=(0.0, 0.0),
                about="the centre marker coplanar with the corners at rest, mirror-labelled: "
                      "the rest height says nothing of the sign"),
        Variant(name="weak", rest_mm=(0.0, 0.0), h_max_mm=(0.15, 0.3),
                about="a flat pouch that inflates 0.15–0.3 mm at most"),
        Variant(name="warm-start", warm_s=30.0,
                about="heated 30 s before the first frame: it starts inflated, then cools"),
    )
}  # fmt: skip
"""The named variants, each one change from the twin but ``issue-16`` (the user's case)."""

# Extra per-pouch parameters of the physics variants (the ``x`` vector of the kernels).
(_CM, _GPM, _GML, _GMA, _SH, _QUENCH, _GS, _W, _RHO, _A, _X0) = range(11)
_NX = 11
EXTRA_RANGES: dict[str, tuple[float, float]] = {
    "spreader_j_per_k": (0.05, 0.10),
    "plate_spreader_w_per_k": (0.10, 0.15),
    "spreader_liquid_w_per_k": (0.08, 0.12),
    "spreader_loss_w_per_k": (0.0005, 0.0015),
    "superheat_k": (2.0, 5.0),
    "quench_k": (0.5, 1.5),
    "surface_fraction": (0.01, 0.05),
    "film_weight": (0.6, 0.9),
    "film_rho": (0.2, 0.4),
    "film_band_mm": (0.15, 0.4),
    "film_x0_mm": (0.3, 0.8),
}
_PHYS = {"twin": 0, "superheat": 1, "film": 2, "superheat+film": 3}
_K = 3  # play operators
_NS = 5 + _K  # state: T_p, T_l, n_v, T_m, nucleated, y_1..y_K
_NAUX = 5
_DRIFT = 0  # float capture state: drift (3), jitter (1), spike offsets (5 × 3)
_JIT = 3
_SPK = 4
_NFS = 4 + 15
_SPIKE_LEFT = cap.STATE_SIZE  # int capture state: the twin's, spikes left (5), burst left (1)
_BURST_LEFT = cap.STATE_SIZE + 5
_NCS = cap.STATE_SIZE + 6


def label_permutation(labels: str) -> np.ndarray:
    """perm[i] = the paper-labelled marker that the variant calls marker i.

    Paper: 1, 0, 3, 4 clockwise (from the inflated side) with 0 at (+, +). Mirrored:
    reflected across the pouch's y axis (0 ↔ 1, 3 ↔ 4), i.e. counter-clockwise.
    Rotated: each corner label moved one place on clockwise.
    """
    ring = [1, 0, 3, 4]  # clockwise
    perm = np.arange(5)
    if labels in ("mirrored", "mirrored-rotated"):
        perm[[0, 1, 3, 4]] = [1, 0, 4, 3]
    if labels in ("rotated", "mirrored-rotated"):
        turned = perm.copy()
        for i, lab in enumerate(ring):
            turned[ring[(i + 1) % 4]] = perm[lab]
        perm = turned
    if labels not in LABELS:
        raise ValueError(f"unknown labelling {labels!r}: one of {', '.join(LABELS)}")
    return perm


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def pose_rotation(pose: str, rng: np.random.Generator) -> np.ndarray | None:
    """capture = R · pouch for ``pose`` (None: keep the twin's random rotation)."""
    if pose == "random":
        return None
    tilt = _rot(0, rng.uniform(-1, 1) * math.radians(5)) @ _rot(1, rng.uniform(-1, 1)
                                                               * math.radians(5))  # fmt: skip
    spin = _rot(2, rng.uniform(0, 2 * math.pi))  # about the pouch's own normal
    yaw = rng.uniform(0, 2 * math.pi)
    if pose in ("z-up", "left-handed"):
        r = _rot(2, yaw) @ tilt @ spin
        if pose == "left-handed":
            r = np.diag([1.0, 1.0, -1.0]) @ r  # z flipped: a left-handed capture frame
        return r
    if pose == "y-up":
        return _rot(1, yaw) @ _rot(0, -math.pi / 2) @ tilt @ spin  # pouch z → capture +Y
    if pose == "upside-down":
        return _rot(2, yaw) @ _rot(0, math.pi) @ tilt @ spin
    if pose == "on-side":
        return _rot(2, yaw) @ _rot(0, math.pi / 2) @ tilt @ spin  # normal horizontal
    raise ValueError(f"unknown pose {pose!r}: one of {', '.join(POSES)}")


def draw_variant_pouch(variant: Variant, seed: int, pouch: str) -> tuple[PouchParams, np.ndarray]:
    """The twin's pouch of that name and seed, posed as the variant says, and its extras."""
    params = draw_pouch(seed, pouch)
    rng = derive_rng(seed, "variant", variant.name, pouch)
    rot = pose_rotation(variant.pose, rng)
    changes = {}
    if rot is not None:
        changes["rotation"] = tuple(map(float, rot.ravel()))
    if variant.rest_mm is not None:
        changes["rest_mm"] = float(rng.uniform(*variant.rest_mm))
    if variant.h_max_mm is not None:
        changes["h_max_mm"] = float(rng.uniform(*variant.h_max_mm))
    extras = np.array([rng.uniform(lo, hi) for lo, hi in EXTRA_RANGES.values()])
    return msgspec.structs.replace(params, **changes), extras


# ---------------------------------------------------------------- kernels


@nb.njit(cache=True)
def _boiling_k(pressure: float) -> float:
    """Boiling point (K) at ``pressure`` Pa: the inverse of the twin's vapour pressure."""
    return 3641.9 / (22.415 - math.log(pressure))


@nb.njit(cache=True)
def _rest_v(p, x, s) -> None:
    rest_state(p, s[:3])
    s[3] = s[0]
    for k in range(4, s.shape[0]):
        s[k] = 0.0


@nb.njit(cache=True)
def _advance_v(s, p, x, kind, duty, dt, nsub) -> None:
    t_p, t_l, n_v, t_m, nuc = s[0], s[1], s[2], s[3], s[4]
    t_a, n_a, n_fill = p[TA], p[NA], p[NL]
    two = kind == 1 or kind == 3
    h = dt / nsub
    for _ in range(nsub):
        n = n_a + n_v
        _, _, pressure = gas_state(n, t_l, p)
        drive = vapour_pressure(t_l) - pressure * n_v / n
        g = p[GE]
        if two:
            t_b = _boiling_k(pressure)
            if nuc == 0.0 and t_l > t_b + x[_SH]:
                nuc = 1.0
            elif nuc == 1.0 and t_l < t_b - x[_QUENCH]:
                nuc = 0.0
            if nuc == 0.0:
                g *= x[_GS]
        if drive > 0.0:
            rate = g * drive * min(1.0, (n_fill - n_v) / (0.1 * n_fill))
        else:
            rate = p[GC] * drive
        if two:
            q_pm = x[_GPM] * (t_p - t_m)
            q_ml = x[_GML] * (t_m - t_l)
            t_p += h * (duty * p[PH] - p[GPA] * (t_p - t_a) - q_pm) / p[CP]
            t_m += h * (q_pm - q_ml - x[_GMA] * (t_m - t_a)) / x[_CM]
        else:
            q_ml = p[GPL] * (t_p - t_l)
            t_p += h * (duty * p[PH] - p[GPA] * (t_p - t_a) - q_ml) / p[CP]
        t_l += h * (q_ml - p[GLA] * (t_l - t_a) - LATENT_J_PER_MOL * rate) / p[CL]
        n_v = min(n_fill, max(0.0, n_v + h * rate))
    s[0], s[1], s[2], s[3], s[4] = t_p, t_l, n_v, t_m, nuc


@nb.njit(cache=True)
def _observe_v(s, p, x, kind, labels, true, aux) -> None:
    """The film's height (hysteresis updated once per frame), markers under the variant's
    labels (``labels[i]``: the variant's label of physical marker i)."""
    n = p[NA] + s[2]
    u, v, _ = gas_state(n, s[1], p)
    h = u * p[HMAX]
    if kind >= 2:
        e = h
        h = e
        for k in range(_K):
            frac = (k + 1) / _K
            band = x[_RHO] * frac * e + x[_A] * frac * min(1.0, e / x[_X0])
            y = min(max(s[5 + k], e - band), e + band)
            s[5 + k] = max(0.0, y)
            h += x[_W] / _K * (s[5 + k] - e)
    observe_at(s, p, h, n, v, labels, true, aux)


@nb.njit(cache=True)
def _student(rng, dof) -> float:
    """A Student-t sample with unit standard deviation (dof > 2; integer part of dof used)."""
    z = cap.normal(rng)
    chi = 0.0
    k = max(3, int(dof))
    for _ in range(k):
        g = cap.normal(rng)
        chi += g * g
    return z / math.sqrt(chi / k) * math.sqrt((k - 2) / k)


@nb.njit(cache=True)
def _capture_rough(true, c, quiet, r, cs, fs, rng, out) -> tuple[int, bool]:
    """The rough capture of one frame: returns (jitter ns, delivered).

    ``quiet`` is ``c`` without noise and jitter: the twin's kernel does the label swaps
    and occlusions with it, and the heavier noise goes on top.
    """
    noise, jitter, max_jitter = c[0], c[1], c[2]
    dof, drift, phi, p_spike = r[0], r[1], r[2], r[3]
    spk_lo, spk_hi, spkf_lo, spkf_hi = r[4], r[5], r[6], r[7]
    p_burst, burst_lo, burst_hi, jcorr = r[8], r[9], r[10], r[11]
    cap.capture(true, quiet, cs[: cap.STATE_SIZE], rng, out)
    for j in range(3):
        fs[_DRIFT + j] = phi * fs[_DRIFT + j] + drift * math.sqrt(1 - phi * phi) * cap.normal(rng)
    for i in range(5):
        if cs[_SPIKE_LEFT + i] == 0 and p_spike > 0.0 and cap.uniform(rng) < p_spike:
            cs[_SPIKE_LEFT + i] = int(spkf_lo) + int(cap.uniform(rng) * (spkf_hi - spkf_lo + 1))
            a = spk_lo + (spk_hi - spk_lo) * cap.uniform(rng)
            g0, g1, g2 = cap.normal(rng), cap.normal(rng), cap.normal(rng)
            norm = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) + 1e-12
            fs[_SPK + 3 * i], fs[_SPK + 3 * i + 1], fs[_SPK + 3 * i + 2] = (
                a * g0 / norm, a * g1 / norm, a * g2 / norm,
            )  # fmt: skip
        spiking = cs[_SPIKE_LEFT + i] > 0
        if spiking:
            cs[_SPIKE_LEFT + i] -= 1
        for j in range(3):
            e = fs[_DRIFT + j] + noise * _student(rng, dof)
            if spiking:
                e += fs[_SPK + 3 * i + j]
            out[i, j] += e  # NaN (occluded) stays NaN
    fs[_JIT] = jcorr * fs[_JIT] + jitter * math.sqrt(1 - jcorr * jcorr) * cap.normal(rng)
    delivered = True
    if cs[_BURST_LEFT] == 0 and p_burst > 0.0 and cap.uniform(rng) < p_burst:
        cs[_BURST_LEFT] = int(burst_lo) + int(cap.uniform(rng) * (burst_hi - burst_lo + 1))
    if cs[_BURST_LEFT] > 0:
        cs[_BURST_LEFT] -= 1
        delivered = False
    return round(min(max_jitter, max(-max_jitter, fs[_JIT]))), delivered


@nb.njit(cache=True)
def _frame_v(p, x, kind, labels, c, quiet, r, rough, s, cs, fs, rng, noisy, true,
             aux) -> tuple[int, bool]:  # fmt: skip
    """Capture one frame of state ``s``: returns (jitter ns, delivered)."""
    _observe_v(s, p, x, kind, labels, true, aux)
    if rough:
        return _capture_rough(true, c, quiet, r, cs, fs, rng, noisy)
    return cap.capture(true, c, cs[: cap.STATE_SIZE], rng, noisy), True


@nb.njit(cache=True)
def _run_v(p, x, kind, labels, c, quiet, r, rough, heater, dt, nsub, s, cs, fs, rng, noisy, true,
           aux, jitter, delivered) -> None:  # fmt: skip
    for i in range(heater.shape[0]):
        jitter[i], delivered[i] = _frame_v(p, x, kind, labels, c, quiet, r, rough, s, cs, fs, rng,
                                           noisy[i], true[i], aux[i])  # fmt: skip
        _advance_v(s, p, x, kind, heater[i], dt, nsub)


# ---------------------------------------------------------------- runs and recordings


@dataclass(frozen=True)
class VariantRun(Run):
    """A simulated run of one pouch of a variant: the twin's :class:`.twin.Run` (its markers
    under the variant's labels, its height positive on inflation), and what the variant adds."""

    delivered: np.ndarray
    """(T,) bool: False for frames the capture never sent (bursts)."""
    params: PouchParams


class VariantTwin:
    """One pouch of a variant, stepped frame by frame (the live twin) or run over a heater
    series (:func:`simulate_variant`): the same numbers either way (a test checks it).

    The interface of :class:`.twin.Twin` — :meth:`capture_now` then :meth:`heat`, ``markers``,
    ``true``, ``jitter_ns``, :meth:`truth` — and ``delivered``: False for a frame the
    variant's capture never sent (the ``rough`` capture's bursts).
    """

    def __init__(
        self,
        variant: Variant | str,
        capture: CaptureParams | None = None,
        *,
        seed: int = 0,
        pouch: str = "",
    ) -> None:
        v = VARIANTS[variant] if isinstance(variant, str) else variant
        capture = capture or CaptureParams()
        if v.noise_mm is not None:
            capture = msgspec.structs.replace(capture, noise_mm=v.noise_mm)
        self.variant, self.capture = v, capture
        self.params, self._x = draw_variant_pouch(v, seed, pouch)
        self._p = self.params.vector()
        self.dt = 1.0 / capture.rate_hz
        self._nsub = max(1, math.ceil(self.dt / MAX_SUBSTEP_S))
        self._kind = _PHYS[v.physics]
        self._labels = np.argsort(label_permutation(v.labels))
        self._c = capture.vector()
        self._quiet = self._c.copy()
        self._quiet[:2] = 0.0  # noise, jitter
        self._r = v.rough.vector(capture.rate_hz)
        self._rough = v.capture == "rough"
        self._s = np.empty(_NS)
        _rest_v(self._p, self._x, self._s)
        self._cs = np.zeros(_NCS, dtype=np.int64)
        self._fs = np.zeros(_NFS)
        self._rng = cap.new_rng(seed, zlib.crc32(pouch.encode()), zlib.crc32(v.name.encode()))
        self.markers, self.true = np.empty((5, 3)), np.empty((5, 3))
        self.aux = np.zeros(_NAUX)
        self.frame = 0
        if warm := round(v.warm_s * capture.rate_hz):
            self.run(np.ones(warm))  # heated before the first frame: never captured
            self.frame = 0
        self.jitter_ns = 0
        self.delivered = True

    def capture_now(self) -> np.ndarray:
        """Capture the frame of the state now (the first half of :meth:`step`)."""
        self.jitter_ns, self.delivered = _frame_v(
            self._p, self._x, self._kind, self._labels, self._c, self._quiet, self._r,
            self._rough, self._s, self._cs, self._fs, self._rng, self.markers, self.true,
            self.aux)  # fmt: skip
        self.frame += 1
        return self.markers

    def heat(self, duty: float) -> None:
        """Heat at ``duty`` for one frame period (the second half of :meth:`step`)."""
        _advance_v(self._s, self._p, self._x, self._kind, float(duty), self.dt, self._nsub)

    def step(self, duty: float) -> np.ndarray:
        self.capture_now()
        self.heat(duty)
        return self.markers

    height_mm = property(lambda self: float(self.aux[0]))
    volume_ul = property(lambda self: float(self.aux[1]))

    def truth(self, pouch: str, seq: int, t_ns: int, duty: float) -> Truth:
        """The :class:`Truth` message of the frame just captured."""
        return truth_message(pouch, seq, t_ns, self.true, duty, *self.aux.tolist())

    def run(self, heater: np.ndarray, t0_ns: int = 0) -> VariantRun:
        """Continue for ``len(heater)`` frames (one duty each) in one Numba call."""
        heater = np.ascontiguousarray(heater, dtype=np.float64)
        if heater.ndim != 1 or not np.all((heater >= 0) & (heater <= 1)):
            raise ValueError("heater must be a 1-D series of duties in [0, 1]")
        n = len(heater)
        noisy, true = np.empty((n, 5, 3)), np.empty((n, 5, 3))
        aux, jitter = np.empty((n, _NAUX)), np.empty(n, dtype=np.int64)
        delivered = np.empty(n, dtype=np.bool_)
        _run_v(self._p, self._x, self._kind, self._labels, self._c, self._quiet, self._r,
               self._rough, heater, self.dt, self._nsub, self._s, self._cs, self._fs, self._rng,
               noisy, true, aux, jitter, delivered)  # fmt: skip
        frames = self.frame + np.arange(n)
        self.frame += n
        t_ns = t0_ns + np.round(frames * (1e9 / self.capture.rate_hz)).astype(np.int64) + jitter
        np.maximum(t_ns, 0, out=t_ns)
        a = aux.T
        return VariantRun(t_ns, noisy, true, a[0], a[1], heater, a[2], a[3], a[4], delivered,
                          self.params)  # fmt: skip


def simulate_variant(
    variant: Variant | str,
    heater: np.ndarray,
    *,
    seed: int = 0,
    pouch: str = "",
    capture: CaptureParams | None = None,
    t0_ns: int = 0,
) -> VariantRun:
    """One pouch of ``variant`` from rest (or, ``warm_s``, heated) through a heater series
    (one duty per frame)."""
    return VariantTwin(variant, capture, seed=seed, pouch=pouch).run(heater, t0_ns)

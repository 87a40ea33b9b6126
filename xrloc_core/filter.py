"""The per-tag particle filter fusing TDoA and PDoA (design and tunables: docs/filter.md).

One :class:`TagFilter` per tag. ``update(m)`` runs one blink: predict with a jump-Markov motion
model that is continuous in time (standing still, or constant velocity under white-noise
acceleration of one of three strengths; regimes switch at rates, so any blink rate gives the same
behaviour per second), weight with the robust likelihood at the online estimate of the noise
(tempered while the cloud is too coarse for it), resample systematically when the ESS drops,
resize the cloud by KLD-sampling, roughen, and watch the fit of the best particle to detect a
diverged filter and re-seed it. A plain blink of a running filter is one call of the fused kernel
``pf._pf_update``; first blinks, gaps, predict-only blinks, re-seeds and odd inputs take the
general path; both decide and end a blink in the same kernels (``pf._blink_begin``,
``pf._blink_end``). All heavy work runs in numba kernels with ``nogil=True``, so filters of
different tags can run in a thread pool beside an asyncio loop; a filter itself is not
thread-safe (one tag, one caller at a time). Every filter owns its random generator state
(xoshiro256**, seeded from ``seed``).
"""

from __future__ import annotations

import math
import threading
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .constants import C_M_S
from .geometry import Setup
from .kernels import pf
from .kernels.likelihood import LP_SIZE, _pack
from .kernels.pf import _pf_update
from .kernels.rng import _fill_uniform, seed_state
from .likelihood import LikelihoodParams, ModelArrays, model_arrays, pack_lp
from .measurement import STATES, Fix, Measurement
from .model import HardwareBias


@dataclass(frozen=True)
class FilterParams:
    """Every tunable of :class:`TagFilter`, SI units."""

    init_density_per_m2: float = 500.0
    """Paper, section 6: particles per m^2 spread uniformly over the room for the first blink."""
    init_speed_sigma_m_s: float = 0.0
    """Spread of the initial velocities. Zero: the agile regime picks up a tag that is already
    moving within a few blinks, while random initial velocities make the weakly observed range
    drift during convergence."""
    n_min: int = 256
    """Floor of the adaptive count: enough to represent a range-elongated cloud and its tails
    (192 costs ~5 % in accuracy, 384 gains ~2 % for 40 % more time)."""
    n_max: int = 0
    """Ceiling of the adaptive count; 0 = the initial count (density * room area)."""
    q_slow_m2_s3: float = 0.3
    """Slow regime: white-acceleration density (m^2/s^3) of a drifting hand or a slow stroll
    (velocity wanders by ~0.5 m/s per second)."""
    q_walk_m2_s3: float = 3.0
    """Walking regime: velocity changes by ~1.7 m/s per second (a walk with turns)."""
    q_agile_m2_s3: float = 30.0
    """Agile regime: sharp turns, flicks and abrupt starts (5.5 m/s per second)."""
    share_slow: float = 0.3
    share_walk: float = 0.4
    share_agile: float = 0.3
    """Where starts and regime switches lead (normalised): the prior mix of moving regimes."""
    start_rate_hz: float = 1.0
    """A standing tag starts moving at this rate (per second)."""
    stop_rate_hz: float = 1.0
    """A moving tag stops dead at this rate: standing particles average a still tag over seconds."""
    switch_rate_hz: float = 6.0
    """A moving tag changes its regime at this rate: mixing the regimes within a fraction of a
    second is what lets the cloud follow a speed-up or a turn."""
    max_substep_s: float = 0.1
    """A longer prediction is split into sub-steps with the speed cap and the walls applied to each."""
    v_max_m_s: float = 5.0
    """Speed cap: a running person or a swung hand; no hand-held tag moves faster."""
    room_margin_m: float = 0.05
    """Particles may sit this far outside the room box (a tag on the wall, survey errors)."""
    wall_turn_zone_m: float = 0.3
    """Within this distance of a wall (of the box with the margin) a tag moving towards it turns
    before it reaches it: hazard speed / distance, the turn point uniform over the distance
    left. Without it only the wall itself turns particles, and a cloud lags a tag that turned
    back a few cm before it. 0 disables."""
    ess_threshold: float = 0.5
    """Resample when ESS < 0.5 N (the usual rule)."""
    temper_ess: float = 0.05
    """Temper the likelihood so that ESS stays >= 0.05 N when the cloud is coarser than it: the
    cloud's area can shrink ~20x per blink, from the room to a few cm^2 in 3-4 blinks."""
    temper_ess_guided: float = 0.02
    """After a guided step the particles already sit where the likelihood is, and a low ESS is
    information (a prediction the blink disagrees with): temper only to keep 2 % of them alive."""
    temper_beta_min: float = 1e-4
    """Smallest tempering exponent (the first blink over a 500/m^2 cloud needs ~1e-3)."""
    kld_bin_m: float = 0.02
    """KLD-sampling histogram cell: a converged cloud occupies a handful of these."""
    kld_epsilon: float = 0.05
    """KLD-sampling bound on the KL error of the sample."""
    kld_z: float = 2.326
    """Upper 1 % quantile of the standard normal (KLD-sampling confidence 0.99)."""
    roughening: float = 0.5
    """Kernel bandwidth as a share of Silverman's rule h = N**(-1/6) (regularised PF)."""
    likelihood: LikelihoodParams = field(default_factory=LikelihoodParams)
    """Noise inflation and outlier caps of the robust likelihood."""
    min_receivers: int = 3
    """Fewer receivers with a TOA or phase make the blink a predict-only step."""
    track_sigma_m: float = 0.05
    """The filter is 'tracking' once the largest position sigma is below 5 cm."""
    divergence_cost: float = 1.3
    """Allowance of the divergence evidence: a CUSUM of the best particle's misfit (-2 log L per
    degree of freedom, every receiver) less this, per tight blink. ~0.8 on the truth; 1.5-3 on
    a point beside the array that fits every receiver but one, or behind a manoeuvre."""
    divergence_evidence: float = 10.0
    """Re-seed when the evidence exceeds this: a misfit of 2.5 re-seeds after ~9 blinks, 1.8
    after ~20; the truth (~0.8, with NLOS receivers) less than once in 10^5 blinks."""
    divergence_clip: float = 3.0
    """A blink adds at most this misfit to the evidence: one NLOS receiver (a different one
    each time) moves it little."""
    divergence_fast_cost: float = 8.0
    """A far worse misfit without the worst receiver (a wrong phase ambiguity costs ~12) re-seeds
    after fewer blinks."""
    divergence_fast_blinks: int = 5
    """Blinks in the median of the fast rule."""
    track_after_blinks: int = 3
    """Blinks after a (re-)seed before the filter may call itself 'tracking'."""
    converge_max_blinks: int = 200
    """Re-seed a filter whose cloud has stayed wider than track_sigma_m for this many blinks."""
    reseed_local_m: float = 0.3
    """A re-seed that keeps the old cloud also spreads a quarter of the weight over a box of this
    half-width around it, 9x denser than the room-wide cloud: a diverged cloud usually sits on a
    peak a few to twenty cm beside the truth (a phase ambiguity beside the array), whose own peak
    is too narrow there for the room-wide cloud's 4.5 cm spacing, and the old cloud would win the
    next blinks again. 0 disables."""
    gap_reseed_s: float = 5.0
    """After this long without a blink the old cloud says nothing: re-seed."""
    late_tolerance_s: float = 1.0
    """A blink up to 1 s older than the last is fused without prediction; an older time means the
    time base was reset (daemon restart, recording spliced): start over."""
    gap_grow_after_s: float = 0.1
    """Gaps longer than ten blinks at 100 Hz spread the cloud enough to grow it first."""
    gap_grow_density_per_m2: float = 2000.0
    """After a gap, grow the cloud to this density over its predicted 3-sigma ellipse."""
    cov_floor_m: float = 0.0002
    """Smallest reported position sigma per axis, and of the roughening jitter's spread: a few
    particles carrying all the weight know nothing finer than the phase noise resolves in one blink
    (0.8 mm per receiver). Keeps the covariance honest when a cloud collapses."""
    cov_nis_gain: float = 0.2
    """Gain per blink of the running mean of the guided blinks' normalised innovation squared / 2
    (1 while the cloud's spread matches the blinks); above 1 it scales the reported covariance:
    a cloud lagging a start or a turn keeps a tight spread while the blinks fall further from
    its prediction (~5 blinks to notice, ~5 to forget)."""
    cov_misfit_gain: float = 0.2
    """Gain per blink of the running mean of the best particle's misfit (every receiver, clipped
    at divergence_clip) that flags a cloud on a wrong peak."""
    cov_misfit_level: float = 2.0
    cov_misfit_width: float = 0.1
    """The running misfit (~0.8 on the truth, 1.0-1.4 with NLOS receivers and a manoeuvre) gives
    the probability of a wrong peak logistic((m - level) / width): 0.5 at a misfit of 2.0."""
    cov_peak_m: float = 0.05
    """How far a wrong peak lies (phase ambiguities a few cm apart beside the array, range
    ridges further out): the reported covariance gets this squared times that probability per axis."""
    guide_share: float = 0.75
    """Share of a converged cloud drawn from the guided proposal (prior x the blink's linearised
    likelihood); the rest comes from the prior, so a poor linearisation cannot lose the track."""
    guide_inflation: float = 2.0
    """The guided proposal uses the blink's information over this factor (wider than the
    posterior: importance sampling stays safe)."""
    guide_max_step_m: float = 0.05
    """A linearisation that moves further from the predicted mean (and further than 4 sigma of
    the predicted cloud) is not trusted."""
    guide_sigma_m: float = 0.25
    """The guided proposal is used once the cloud's largest sigma is below this (a cloud on one
    peak, its range spread up to tens of cm far from the array or at low rates)."""
    guide_outlier_sigma: float = 4.0
    """Receivers this many sigmas off the others are left out of the linearisation (NLOS)."""
    noise_gain: float = 0.005
    """Gain of the noise estimate per converged blink: it follows a change over ~200 blinks."""
    noise_warmup: float = 8.0
    """At first the estimate is a running mean: gain 1 / (k + warmup) after k blinks."""
    noise_clip: float = 1.5
    """Largest log step of one blink (an NLOS receiver or a bad blink moves the estimate little)."""
    noise_scale_min: float = 0.5
    noise_scale_max: float = 3.0
    """The noise estimate stays within these multiples of the declared [noise] sigmas."""

    def __post_init__(self) -> None:
        for name, v in asdict(self).items():
            if name == "likelihood":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"FilterParams.{name} must be a finite number, got {v!r}")
        if self.init_density_per_m2 <= 0 or self.n_min < 16 or self.n_max < 0:
            raise ValueError("init_density_per_m2 must be > 0, n_min >= 16, n_max >= 0")
        if not (0 < self.ess_threshold <= 1 and 0 < self.temper_ess < 1 and 0 < self.temper_beta_min < 1
                and 0 < self.temper_ess_guided < 1):
            raise ValueError("ess_threshold in (0, 1], temper_ess and temper_beta_min in (0, 1)")
        if min(self.q_slow_m2_s3, self.q_walk_m2_s3, self.q_agile_m2_s3, self.share_slow, self.share_walk,
               self.share_agile, self.start_rate_hz, self.stop_rate_hz, self.switch_rate_hz) < 0 \
                or self.share_slow + self.share_walk + self.share_agile <= 0:
            raise ValueError("regime densities, shares and rates must be >= 0 (and some share > 0)")
        if self.reseed_local_m < 0:
            raise ValueError("reseed_local_m must be >= 0")
        if not (self.max_substep_s > 0 and self.v_max_m_s > 0 and self.wall_turn_zone_m >= 0):
            raise ValueError("max_substep_s and v_max_m_s must be > 0, wall_turn_zone_m >= 0")
        if not (0 <= self.guide_share <= 1 and self.guide_inflation >= 1 and self.guide_max_step_m > 0
                and self.guide_outlier_sigma > 0):
            raise ValueError("guide_share in [0, 1], guide_inflation >= 1, guide_max_step_m and "
                             "guide_outlier_sigma > 0")
        if not (0 < self.noise_gain <= 1 and self.noise_warmup >= 1 and self.noise_clip > 0
                and 0 < self.noise_scale_min <= 1 <= self.noise_scale_max):
            raise ValueError("noise_gain in (0, 1], noise_warmup >= 1, noise_clip > 0, "
                             "noise_scale_min <= 1 <= noise_scale_max")
        if min(self.divergence_fast_blinks, self.track_after_blinks) < 1:
            raise ValueError("divergence_fast_blinks and track_after_blinks must be >= 1")
        if not (0 < self.cov_nis_gain <= 1 and 0 < self.cov_misfit_gain <= 1 and self.cov_misfit_width > 0
                and self.cov_misfit_level > 0 and self.cov_peak_m >= 0):
            raise ValueError("cov_nis_gain and cov_misfit_gain in (0, 1], cov_misfit_level and "
                             "cov_misfit_width > 0, cov_peak_m >= 0")
        if not (self.divergence_evidence > 0 and self.divergence_clip > self.divergence_cost > 0):
            raise ValueError("divergence_evidence > 0 and divergence_clip > divergence_cost > 0")
        if self.min_receivers < 2:
            raise ValueError("min_receivers must be at least 2")


_new_object = object.__new__
_FIX_DIRECT = ([f.name for f in fields(Fix)] == ["tag", "seq", "t", "x", "y", "z", "vx", "vy", "cov", "state",
                                                 "p_static"]
               and not hasattr(Fix, "__post_init__") and "__slots__" not in vars(Fix))
"""Fix is a plain frozen dataclass, so a converged blink fills the new record's __dict__ directly
(~0.4 us instead of ~1.1 us for the generated __init__ with its object.__setattr__ calls, a
twentieth of the update). Should Fix ever validate in __post_init__, use slots or change its
fields, this is False and the constructor is used."""


class TagFilter:
    """Particle filter of one tag. ``update`` returns a :class:`Fix` or None (predict-only step).

    Attributes: ``state`` ("converging" | "tracking" | "lost"), ``n_particles``, ``reseeds``,
    ``noise_scale`` (the estimated noise as multiples of the declared TDoA and PDoA sigmas).
    """

    def __init__(self, setup: Setup, bias: HardwareBias | None = None,
                 params: FilterParams | None = None, seed: int | None = None, tag: str = "") -> None:
        self.setup = setup
        self.params = params or FilterParams()
        self.tag = tag
        self._seed = seed
        p = self.params
        room = setup.room
        self._n_init = max(int(math.ceil(p.init_density_per_m2 * room.area_m2)), p.n_min)
        self._n_max = max(p.n_max or self._n_init, self._n_init, p.n_min)
        self._tag_z = setup.room.tag_z
        self._ma = model_arrays(setup, bias)
        r = self._nr = self._ma.n
        # tunables, bias and antennas in one array (one kernel argument), as views by name
        self._pk = np.zeros(pf.model_size(r))
        self._fp = self._pk[:pf.FP_SIZE]
        self._fp[:] = _pack_fp(p, setup, self._ma, self._n_max)
        self._bias_rows = self._pk[pf.FP_SIZE:pf.FP_SIZE + 4 * r].reshape(4, r)
        self._ants = self._pk[pf.FP_SIZE + 4 * r:].reshape(r, 3)
        self._set_model(self._ma)
        self._cap = 0
        self._args: tuple | None = None
        self._args_scratch: _Scratch | None = None
        self._uargs: tuple | None = None
        self._uargs_scratch: _Scratch | None = None
        # between blinks: the results st, the counters and the divergence windows in one array,
        # so that the fused kernel keeps them without a Python attribute per blink
        self._bk = np.zeros(pf.bk_size(self._fp, r))
        self._st = self._bk[:pf.ST_SIZE]
        self._lp = self._bk[pf.BK_LP:pf.BK_LP + LP_SIZE]  # at the estimated noise
        self._rho, self._ph, self._vt, self._vp = self._bk[len(self._bk) - 4 * r:].reshape(4, r)
        self._reserve(max(4 * p.n_min, 64))
        self.reset()

    # -- public --------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the tag: the next blink starts from the uniform cloud; the RNG restarts from the seed."""
        self._rs = seed_state(self._seed)
        self._args = self._uargs = None
        self.n_particles = 0
        self.state = "converging"
        self._t_last = None
        self._clear_windows()
        self._since_seed = 0
        self._loose = 0
        self._lost = False
        self._cost = 0.0
        self.reseeds = 0
        pf._noise_reset(self._bk, self._fp)
        pf._doubt_reset(self._bk)

    def set_bias(self, bias: HardwareBias) -> None:
        """Use a new hardware bias from the next blink on (the cloud is kept; the noise estimate
        starts again, since the residuals it came from belonged to the old model)."""
        self._set_model(model_arrays(self.setup, bias))
        self._args = self._uargs = None
        pf._noise_reset(self._bk, self._fp)

    @property
    def last_cost(self) -> float:
        """The last blink's misfit: -2 log L per degree of freedom of the best particle, without
        its worst receiver (about 0.75 on the truth)."""
        return float(self._bk[pf.BK_COST])

    @property
    def noise_scale(self) -> tuple[float, float]:
        """The estimated measurement noise as multiples of the declared pair sigmas (TDoA, PDoA);
        (1.0, 1.0) until the filter has tracked for a few blinks."""
        return (math.sqrt(self._bk[pf.BK_NOISE_T]), math.sqrt(self._bk[pf.BK_NOISE_P]))

    @property
    def noise_blinks(self) -> int:
        """Converged blinks that went into :attr:`noise_scale`."""
        return int(self._bk[pf.BK_NOISE_N])

    @property
    def n_particles(self) -> int:
        return int(self._bk[pf.BK_N])

    @n_particles.setter
    def n_particles(self, n: int) -> None:
        self._bk[pf.BK_N] = n

    @property
    def state(self) -> str:
        return STATES[int(self._bk[pf.BK_STATE])]

    @state.setter
    def state(self, s: str) -> None:
        self._bk[pf.BK_STATE] = STATES.index(s)

    def update(self, m: Measurement) -> Fix | None:
        """Fuse one blink; None when fewer than ``min_receivers`` receivers saw it (predict only).

        Raises ValueError for arrays of the wrong size or infinite values (the filter is untouched).
        """
        # a plain blink of a running filter is one kernel call; everything else (and any input
        # the kernel's single signature does not take) goes through the general path
        sc = getattr(_local, "scratch", None)
        args = self._uargs
        if args is None or self._uargs_scratch is not sc:
            args = self._update_args(sc)
        try:
            t = float(m.t)
            r = _pf_update(m.toa, m.phase, t, *args)
        except TypeError:
            return self._update_general(m)
        code = r[0]
        if code < 0:
            return self._update_general(m)
        if code >= pf.UPDATE_RESEED:
            return self._reseed(m, t, code == pf.UPDATE_RESEED_KEEP)
        return self._make_fix(m, t, r)

    def _make_fix(self, m: Measurement, t: float, r: tuple) -> Fix:
        """The Fix of a blink from the (code, x, y, vx, vy, cxx, cxy, cyy, p_static) tuple that
        :func:`pf._blink_end` returns (for either path)."""
        if not _FIX_DIRECT:
            return Fix(self.tag or m.tag, m.seq, t, r[1], r[2], self._tag_z, r[3], r[4],
                       ((r[5], r[6]), (r[6], r[7])), STATES[r[0]], r[8])
        fix = _new_object(Fix)
        d = fix.__dict__
        d["tag"] = self.tag or m.tag
        d["seq"] = m.seq
        d["t"] = t
        d["x"] = r[1]
        d["y"] = r[2]
        d["z"] = self._tag_z
        d["vx"] = r[3]
        d["vy"] = r[4]
        d["cov"] = ((r[5], r[6]), (r[6], r[7]))
        d["state"] = STATES[r[0]]
        d["p_static"] = r[8]
        return fix

    def particles(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the cloud: states (n, 4) [x, y, vx, vy] (the velocities are each particle's mean)
        and normalised weights (n,)."""
        n = self.n_particles
        s = np.column_stack([self._px[:n], self._py[:n], self._vx[:n], self._vy[:n]])
        w = np.exp(self._logw[:n] - np.max(self._logw[:n]))
        return s, w / w.sum()

    def set_particles(self, states: np.ndarray, t: float) -> None:
        """Replace the cloud (n, 4) with equal weights at time t (tests, hand-over between modules)."""
        s = np.asarray(states, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != 4 or not 1 <= len(s) <= self._n_max or not np.all(np.isfinite(s)):
            raise ValueError(f"states must be finite with shape (1..{self._n_max}, 4), got {s.shape}")
        n = len(s)
        self._reserve(4 * max(n, self.params.n_min))
        self._px[:n], self._py[:n], self._vx[:n], self._vy[:n] = s.T
        self._mo[:n] = np.where((s[:, 2] != 0) | (s[:, 3] != 0), 2.0, 0.0)  # moving: walking regime
        self._pv[:n] = 0.0
        self._logw[:n] = -math.log(n)
        self.n_particles = n
        self._t_last = float(t)
        self._since_seed = 0
        self.state = "converging"

    # -- bookkeeping kept in self._bk ----------------------------------------------------------

    @property
    def _t_last(self) -> float | None:
        t = float(self._bk[pf.BK_T_LAST])
        return None if math.isnan(t) else t

    @_t_last.setter
    def _t_last(self, t: float | None) -> None:
        self._bk[pf.BK_T_LAST] = math.nan if t is None else t

    @property
    def _since_seed(self) -> int:
        return int(self._bk[pf.BK_SINCE_SEED])

    @_since_seed.setter
    def _since_seed(self, k: int) -> None:
        self._bk[pf.BK_SINCE_SEED] = k

    @property
    def _loose(self) -> int:
        return int(self._bk[pf.BK_LOOSE])

    @_loose.setter
    def _loose(self, k: int) -> None:
        self._bk[pf.BK_LOOSE] = k

    @property
    def _lost(self) -> bool:
        return bool(self._bk[pf.BK_LOST])

    @_lost.setter
    def _lost(self, lost: bool) -> None:
        self._bk[pf.BK_LOST] = 1.0 if lost else 0.0

    @property
    def _cost(self) -> float:
        return float(self._bk[pf.BK_COST])

    @_cost.setter
    def _cost(self, c: float) -> None:
        self._bk[pf.BK_COST] = c

    # -- internals -----------------------------------------------------------------------------

    def _update_args(self, sc: _Scratch | None) -> tuple:
        """The arguments of :func:`pf._pf_update` after (toa, phase, t), for scratch sc."""
        if sc is None:
            sc = _scratch(self._nr, self._cap)
        self._uargs = (self._state, self._rs, self._pk, self._bk, sc.f)
        self._uargs_scratch = sc
        return self._uargs

    def _set_model(self, ma: ModelArrays) -> None:
        self._ma = ma
        self._bias_rows[:] = (ma.alpha, ma.beta, ma.gamma, ma.delta_m)
        self._ants[:] = ma.ants

    def _update_general(self, m: Measurement) -> Fix | None:
        """:meth:`update` for every case: checks, first blink, gaps, predict-only, resizing."""
        r = self._nr
        toa = m.toa if m.toa.dtype == np.float64 else np.asarray(m.toa, dtype=np.float64)
        phase = m.phase if m.phase.dtype == np.float64 else np.asarray(m.phase, dtype=np.float64)
        if toa.shape != (r,) or phase.shape != (r,):
            raise ValueError(f"toa and phase must have shape ({r},), got {toa.shape} and {phase.shape}")
        t = float(m.t)
        if not math.isfinite(t):
            raise ValueError(f"measurement time must be finite, got {m.t!r}")
        nt, npp = _pack(toa, phase, C_M_S, self._rho, self._ph, self._vt, self._vp)
        if nt < 0:
            raise ValueError("toa and phase must be finite or NaN (missed)")
        act, dt, t_last = pf._blink_begin(self._bk, self._fp, t, nt, npp)
        if act == pf.ACT_IGNORE:
            return None
        self._bk[pf.BK_T_LAST] = t_last
        if act == pf.ACT_SEED or act == pf.ACT_SEED_IDLE:
            self._seed_cloud()
            if act == pf.ACT_SEED_IDLE:
                return None
        elif act == pf.ACT_PREDICT:
            self._predict_only(dt)
            return None
        elif act == pf.ACT_GROW:
            self._grow_for_gap(dt)
        r = pf._blink_end(self._bk, self._fp, self._step(dt))
        if r[0] >= pf.UPDATE_RESEED:
            return self._reseed(m, t, r[0] == pf.UPDATE_RESEED_KEEP)
        return self._make_fix(m, t, r)

    def _reseed(self, m: Measurement, t: float, keep: bool) -> Fix:
        """The blink showed a diverged (``keep``: keep the old cloud beside the new) or stuck
        filter: re-seed and fuse the same blink again."""
        self._seed_cloud(keep=keep)
        self.reseeds += 1
        return self._make_fix(m, t, pf._blink_restart(self._bk, self._fp, self._step(0.0)))

    def _reserve(self, cap: int) -> None:
        """Resize the state arrays to capacity ``cap`` (>= n_particles), keeping the particles.

        A converged filter keeps a few hundred particles, so its memory shrinks with it; the cloud
        may grow to the capacity within one blink (KLD), and the capacity follows at the next.
        """
        cap = int(min(max(cap, self.n_particles if self._cap else 0), self._n_max))
        if cap == self._cap:
            return
        state = np.zeros((7, cap))
        if self._cap:
            state[:, :self.n_particles] = self._state[:, :self.n_particles]
        self._state = state
        self._px, self._py, self._vx, self._vy, self._mo, self._logw, self._pv = state
        self._cap = cap
        self._args = self._uargs = None
        self._fp[pf.FP_N_MAX] = cap

    def _seed_cloud(self, keep: bool = False) -> None:
        """Spread the initial cloud over the room. With ``keep`` the current particles stay in it
        with half the weight: when the misfit was only a lag behind a sharp turn, the old cloud
        wins the next blink and nothing is lost; when it was a wrong peak, the new one takes over.
        Half of the new particles then go into a box of +-reseed_local_m around the old cloud
        (a quarter of the weight), the rest over the room."""
        n = self._n_init
        old = None
        if keep and 0 < self.n_particles < n:
            m = self.n_particles
            old = (self._state[:, :m].copy(), m)
        self._reserve(n)
        sc = _scratch(self._nr, self._cap)
        room = self.setup.room
        pf._seed(self._px, self._py, self._vx, self._vy, self._mo, self._logw, self._pv, n, self._rs,
                 room.min[0], room.max[0], room.min[1], room.max[1], self.params.init_speed_sigma_m_s, sc.z, sc.u)
        if old is not None:
            # the old cloud, tiled to half the particles so that it alone can carry the ESS
            kept, m = old
            half = n // 2
            tiled = kept[:, np.arange(half) % m] if half > m else kept
            mt = tiled.shape[1]
            lw = tiled[5] - np.max(tiled[5])
            lw -= math.log(np.exp(lw).sum())
            self._state[:5, :mt] = tiled[:5]
            self._pv[:mt] = tiled[6]
            self._logw[:mt] = lw + math.log(0.5)
            self._logw[mt:n] = math.log(0.5 / (n - mt))
            r = self.params.reseed_local_m
            nl = (n - mt) // 2
            if r > 0 and nl >= 16:
                # the prior (1/2 old cloud, 1/4 box around it, 1/4 room), each part equally weighted
                w = np.exp(lw)
                cx, cy = float(w @ tiled[0]), float(w @ tiled[1])
                lo_x, hi_x = max(cx - r, room.min[0]), min(cx + r, room.max[0])
                lo_y, hi_y = max(cy - r, room.min[1]), min(cy + r, room.max[1])
                if hi_x > lo_x and hi_y > lo_y:
                    box = np.zeros((7, nl))
                    pf._seed(*box, nl, self._rs, lo_x, hi_x, lo_y, hi_y, self.params.init_speed_sigma_m_s,
                             sc.z, sc.u)
                    self._state[:, mt:mt + nl] = box
                    self._logw[mt:mt + nl] = math.log(0.25 / nl)
                    self._logw[mt + nl:n] = math.log(0.25 / (n - mt - nl))
        self.n_particles = n
        self._clear_windows()
        self._since_seed = 0
        self.state = "converging"

    def _clear_windows(self) -> None:
        pf._clear_windows(self._bk)

    def _predict_only(self, dt: float) -> None:
        if dt <= 0.0:
            return
        sc = _scratch(self._nr, self._cap)
        pf._predict_steps(self._px, self._py, self._vx, self._vy, self._mo, self._pv, self.n_particles, dt, self._rs,
                          sc.z, sc.u, self._fp, sc.mats, self._st)

    def _grow_for_gap(self, dt: float) -> None:
        """Before a long prediction, duplicate particles so the spread-out cloud stays dense enough."""
        p = self.params
        st = self._st.tolist()
        sv2 = max(st[pf.ST_CVXX], st[pf.ST_CVYY]) + st[pf.ST_PV] + st[pf.ST_VX] ** 2 + st[pf.ST_VY] ** 2
        # the motion model's spread over dt: velocity uncertainty and the strongest regime's
        # white acceleration (position variance q dt^3 / 3)
        q = max(p.q_slow_m2_s3, p.q_walk_m2_s3, p.q_agile_m2_s3)
        spread2 = st[pf.ST_SIGMA] ** 2 + min(sv2, p.v_max_m_s ** 2) * dt * dt + q * dt ** 3 / 3.0
        need = int(p.gap_grow_density_per_m2 * math.pi * 9.0 * spread2)
        n = self.n_particles
        need = min(max(need, n), self._n_max)
        if need <= n:
            return
        self._reserve(need)
        sc = _scratch(self._nr, self._cap)
        w = np.exp(self._logw[:n] - np.max(self._logw[:n]))
        sc.w[:n] = w / w.sum()
        _fill_uniform(self._rs, sc.u, 1)
        pf._systematic(sc.w, n, need, sc.u[0], sc.idx)
        idx = sc.idx[:need].copy()
        for arr in (self._px, self._py, self._vx, self._vy, self._mo, self._pv):
            arr[:need] = arr[idx]
        self._logw[:need] = -math.log(need)
        self.n_particles = need

    def _step(self, dt: float) -> int:
        """One kernel step (results in ``self._st``); returns the new particle count."""
        n = self.n_particles
        m = max(n, self.params.n_min)
        if self._cap < min(2 * m, self._n_max) or self._cap > 8 * m:
            self._reserve(4 * m)
        sc = _scratch(self._nr, self._cap)
        args = self._args
        if args is None or self._args_scratch is not sc:
            ma = self._ma
            args = self._args = (
                self._px, self._py, self._vx, self._vy, self._mo, self._logw, self._pv, self._rs, self._fp,
                ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta, ma.gamma, ma.delta_m, self._rho,
                self._ph, self._vt, self._vp, self._lp, sc.f, self._st)
            self._args_scratch = sc
        n = pf._pf_step(*args, n, dt, pf._guide_ok(self._bk, self._fp))
        self._bk[pf.BK_N] = n
        return n


def _pack_fp(p: FilterParams, setup: Setup, ma: ModelArrays, n_limit: int) -> np.ndarray:
    """The kernels' tunables (pf.FP_SIZE,) from the parameters, the room and the model; FP_N_MAX
    (the capacity) is set by the filter."""
    room = setup.room
    fp = np.zeros(pf.FP_SIZE)
    fp[pf.FP_V_MAX] = p.v_max_m_s
    fp[pf.FP_XMIN] = room.min[0] - p.room_margin_m
    fp[pf.FP_XMAX] = room.max[0] + p.room_margin_m
    fp[pf.FP_YMIN] = room.min[1] - p.room_margin_m
    fp[pf.FP_YMAX] = room.max[1] + p.room_margin_m
    fp[pf.FP_ESS_FRAC] = p.ess_threshold
    fp[pf.FP_TEMPER_FRAC] = p.temper_ess
    fp[pf.FP_KLD_BIN] = p.kld_bin_m
    fp[pf.FP_KLD_EPS] = p.kld_epsilon
    fp[pf.FP_KLD_Z] = p.kld_z
    fp[pf.FP_N_MIN] = p.n_min
    fp[pf.FP_ROUGH] = p.roughening
    fp[pf.FP_BETA_MIN] = p.temper_beta_min
    fp[pf.FP_SUBSTEP] = p.max_substep_s
    fp[pf.FP_MIN_RX] = p.min_receivers
    fp[pf.FP_GAP_GROW] = p.gap_grow_after_s
    fp[pf.FP_GAP_RESEED] = p.gap_reseed_s
    fp[pf.FP_LATE_TOL] = p.late_tolerance_s
    fp[pf.FP_N_LIMIT] = n_limit
    fp[pf.FP_TRACK_SIGMA] = p.track_sigma_m
    fp[pf.FP_TRACK_AFTER] = p.track_after_blinks
    fp[pf.FP_DIV_COST] = p.divergence_cost
    fp[pf.FP_DIV_EVIDENCE] = p.divergence_evidence
    fp[pf.FP_DIV_CLIP] = p.divergence_clip
    fp[pf.FP_DIV_FAST_COST] = p.divergence_fast_cost
    fp[pf.FP_DIV_FAST_BLINKS] = p.divergence_fast_blinks
    fp[pf.FP_CONVERGE_MAX] = p.converge_max_blinks
    fp[pf.FP_NOISE_GAIN] = p.noise_gain
    fp[pf.FP_NOISE_WARMUP] = p.noise_warmup
    fp[pf.FP_NOISE_CLIP] = p.noise_clip
    fp[pf.FP_NOISE_LO] = p.noise_scale_min
    fp[pf.FP_NOISE_HI] = p.noise_scale_max
    fp[pf.FP_GUIDE_SHARE] = p.guide_share
    fp[pf.FP_GUIDE_INFLATION] = p.guide_inflation
    fp[pf.FP_GUIDE_MAX_STEP] = p.guide_max_step_m
    fp[pf.FP_GUIDE_OUTLIER] = p.guide_outlier_sigma
    fp[pf.FP_GUIDE_SIGMA] = p.guide_sigma_m
    fp[pf.FP_TEMPER_GUIDED] = p.temper_ess_guided
    fp[pf.FP_COV_FLOOR] = p.cov_floor_m
    fp[pf.FP_WALL_ZONE] = p.wall_turn_zone_m
    fp[pf.FP_COV_NIS_GAIN] = p.cov_nis_gain
    fp[pf.FP_COV_MISFIT_GAIN] = p.cov_misfit_gain
    fp[pf.FP_COV_MISFIT_LEVEL] = p.cov_misfit_level
    fp[pf.FP_COV_MISFIT_WIDTH] = p.cov_misfit_width
    fp[pf.FP_COV_PEAK] = p.cov_peak_m
    fp[pf.FP_KWAVE] = ma.kwave
    fp[pf.FP_TAG_Z] = ma.tag_z
    fp[pf.FP_Q:pf.FP_Q + pf.NREG] = (0.0, p.q_slow_m2_s3, p.q_walk_m2_s3, p.q_agile_m2_s3)
    fp[pf.FP_GEN:pf.FP_GEN + pf.NREG * pf.NREG] = regime_generator(p).ravel()
    fp[pf.FP_LP:pf.FP_LP + LP_SIZE] = pack_lp(setup, p.likelihood)
    return fp


def regime_generator(p: FilterParams) -> np.ndarray:
    """The motion regimes' generator matrix (NREG, NREG), rates in 1/s (rows sum to zero):
    0 standing -> moving at start_rate_hz, moving -> 0 at stop_rate_hz, moving -> another moving
    regime at switch_rate_hz; starts and switches go to the moving regimes in proportion to their
    shares."""
    share = np.array([p.share_slow, p.share_walk, p.share_agile], dtype=np.float64)
    share = share / share.sum()
    g = np.zeros((pf.NREG, pf.NREG))
    g[0, 1:] = p.start_rate_hz * share
    for r in range(1, pf.NREG):
        g[r, 0] = p.stop_rate_hz
        others = share.copy()
        others[r - 1] = 0.0
        if others.sum() > 0:
            g[r, 1:] += p.switch_rate_hz * others / others.sum()
    g[np.diag_indices(pf.NREG)] = 0.0
    g[np.diag_indices(pf.NREG)] = -g.sum(axis=1)
    return g


class _Scratch:
    """Work arrays of the kernels for ``cap`` particles and ``nr`` receivers: one buffer f (what
    the kernels take) and, for the Python side, its views by name (``pf._views``)."""

    def __init__(self, nr: int, cap: int) -> None:
        self.nr = nr
        self.cap = cap
        self.f = np.zeros(pf.scratch_size(nr, cap))
        (self.ll, self.w, self.tmp, self.z, self.u, self.ws, self.work, self.llt, self.mats, self.tab,
         self.idx, self.table) = pf._views(self.f, nr)


_local = threading.local()


def _scratch(nr: int, cap: int) -> _Scratch:
    """This thread's scratch arrays, grown to at least ``cap`` particles.

    Scratch holds nothing between calls, so one set per thread serves all its filters: a
    converged filter then owns only its particles (a few kB), not buffers for the initial cloud.
    """
    sc = getattr(_local, "scratch", None)
    if sc is None or sc.nr != nr or sc.cap < cap:
        sc = _Scratch(nr, max(cap, sc.cap if sc is not None and sc.nr == nr else 0))
        _local.scratch = sc
    return sc

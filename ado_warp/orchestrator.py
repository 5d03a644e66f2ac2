"""The orchestrator (paper Sec. IV): competence of every model, the selection score, safety rules.

**Competence.** For model i and terrain cluster k (K = 1 for the reactive form) the orchestrator
keeps the error E_{i,k} [m + rad], its variance V_{i,k} [(m + rad)^2] and the evidence behind
them (the summed responsibilities of the windows that informed them: the window count for K = 1),
and per model the inference time C_i [ms]. A counterfactual window with discounted error e (the
paper's e_i, :func:`ado_warp.kernels.competence.discounted_errors`) and cluster responsibilities
p_k = P(k | xi at the window start) updates, windows in the order given (oldest first), with
g = eta p_k (Eqs. 1-2 and their Sec. IV-B form)::

    E_{i,k} <- (1 - g) E_{i,k} + g e
    V_{i,k} <- (1 - g) V_{i,k} + g (e - E_{i,k})^2      # E_{i,k} already updated (Eqs. 1, 2 in order)

For the terrain clusters of the proactive form (K > 1: every column but the last, which is the
competence over all terrain) the rate is ``ado.cluster_eta`` = eta_map instead, with a warm-up:
g = p_k max(eta_map, 1 / W_k), W_k the cluster's evidence including this window, i.e. the
weighted running mean of its windows until W_k reaches 1 / eta_map, then an EMA. The all-terrain
column tracks the recent windows (eta: about 20 windows, 0.4 s at the control rate), as the
reactive score needs; a terrain cluster's entry is the map's knowledge of that terrain, which
must outlast the last few windows that started on it (consecutive windows overlap in all but
one cycle of their 4.5 s: an EMA at eta would hold the last 0.4 s of them, e.g. only the windows
that left a rough patch onto flat ground). eta_map = 0 gives every column eta (the paper's form).

Without responsibilities every cluster gets p_k = 1. A non-finite error (a model that diverged,
an invalid window) or a window whose responsibilities are not finite changes nothing; it is
counted in :attr:`Orchestrator.skipped`.

**Initial competence** before any evidence: E = ``ado.initial_error`` and V = ``ado.initial_variance``
(both 0 by default) for every model and cluster, so the first choice is made by C alone: the
fastest model, M1 with the paper's latencies. (The models updated less often, the inactive ones,
stay nearer these values for longer: with E = 0 that is optimistic, so early on the orchestrator
tends to try them.) C is the platform profile's figure
(``ado.latency_profile``, :data:`LATENCY_PROFILES`), or, for "measured", the EMA of this device's
timings (:meth:`Orchestrator.record_latency`; the first timing sets it, then learning rate
``ado.latency_eta``); a model without a timing cannot be scored (time every captured cycle at
start-up).

**Selection** (:meth:`Orchestrator.select`), every cycle::

    J_i = sum_k P(k | xi_future) [alpha E_{i,k} + beta V_{i,k} + gamma C_i]      (Eq. 3)

with P normalised to sum 1 (uniform when none is given: the reactive score for K = 1). The choice
is argmin J. **Tie rule**: scores within a relative 1e-12 of the minimum tie; among them the lower
C wins, then the earlier model in the library. **Hysteresis** (``ado.switch_margin`` = m, 0 = off,
the paper's rule): the active model stays while ``J_active <= J_min + m |J_min|``. **Safety**: a choice whose C exceeds
``ado.budget_ms`` (the control period budget) is replaced by the fastest model that meets it (or
the fastest of all if none does); a model excluded this cycle (:meth:`Orchestrator.exclude`: it
raised, or returned non-finite states) is replaced by the library's first model M1 (or, were M1
excluded too, the fastest model not excluded). Every replacement is logged with its reason.

Competence is saved to and loaded from a plain JSON file (:meth:`Orchestrator.save`,
:meth:`Orchestrator.load`), checked against the model library on load.

E, V, C and the evidence are float64 NumPy arrays on the host: an M x K table (3 models, a
handful of clusters) that the selection reads every cycle. Keeping it on the host costs a few
microseconds of NumPy per cycle and no device synchronisation; the replay errors it folds in come
back from the device anyway (:class:`ado_warp.ado.ReactiveADO`), and the errors themselves are the
Warp kernel :func:`ado_warp.kernels.competence.discounted_errors` (tested against the NumPy float64
reference :mod:`ado_warp.metrics`); the EMA and the score are tested against hand-computed values.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import warp as wp

from ado_warp.config import AdoConfig

__all__ = [
    "LATENCY_PROFILES",
    "MEASURED",
    "FILE_FORMAT",
    "FILE_VERSION",
    "CompetenceFileError",
    "NoModelAvailable",
    "Orchestrator",
]

_log = logging.getLogger(__name__)

MEASURED = "measured"
"""Latency source: time the models on this device (:meth:`Orchestrator.record_latency`)."""

LATENCY_PROFILES: dict[str, dict[str, float]] = {
    # NVIDIA Jetson Orin NX: the paper's Table II, row "Inference Time (ms)", of the fixed-model
    # deployments M1 (2.70 ms), M2 (12.5 ms) and M3 (17.4 ms).
    "orin_nx": {"m1": 2.70, "m2": 12.5, "m3": 17.4},
}
"""Platform latency profiles: profile name -> model name -> inference time [ms]."""

FILE_FORMAT = "ado-warp competence"
FILE_VERSION = 1
_TIE_RTOL = 1e-12


class CompetenceFileError(ValueError):
    """A competence file is corrupt or does not match the model library."""


class NoModelAvailable(RuntimeError):
    """Every model of the library is excluded this cycle (the stack must stop the robot)."""


def _host(a) -> np.ndarray:
    return a.numpy() if isinstance(a, wp.array) else np.asarray(a)


def _mixture(weights: np.ndarray, means: np.ndarray, variances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance (law of total variance) of a mixture whose components lie along the last
    axis (means and variances broadcast against the weights); the weights need not sum to 1.
    Returns both with that axis kept (size 1)."""
    total = weights.sum(axis=-1, keepdims=True)
    mean = (weights * means).sum(axis=-1, keepdims=True) / total
    var = (weights * (variances + (means - mean) ** 2)).sum(axis=-1, keepdims=True) / total
    return mean, var


def _check_weights(alpha: float, beta: float, gamma: float) -> tuple[float, float, float]:
    out = []
    for name, v in (("alpha", alpha), ("beta", beta), ("gamma", gamma)):
        v = float(v)
        if not (v >= 0.0 and math.isfinite(v)):
            raise ValueError(f"ado.{name} = {v}: a score weight must be finite and at least 0")
        out.append(v)
    return tuple(out)


class Orchestrator:
    """Competence of a model library and the per-cycle model choice.

    Attributes:
        models: model names in library order (the first is the fallback M1).
        cfg: the ``[ado]`` settings.
        clusters: K, terrain clusters of the competence map (1 = reactive form).
        E: error EMA [m + rad], (M, K) float64.
        V: variance EMA [(m + rad)^2], (M, K) float64.
        evidence: summed responsibilities of the windows that updated each (model, cluster),
            (M, K) float64 (the window count for K = 1).
        recent: each cluster's share of the all-terrain column's windows, (M, K) float64: the EMA
            at that column's rate of P(k | xi) (the last column's entry is its own, 1 - (1 - eta)^n);
            not saved with the competence (a run's last ~20 windows say nothing of the next run).
        C: inference time used in J [ms] (profile or measured), (M,) float64 (NaN = unknown).
        measured_ms: EMA of this device's timings [ms], (M,) float64 (NaN before the first).
        latency_counts: timings recorded per model, (M,) int64.
        skipped: windows skipped per model (non-finite error or responsibilities), (M,) int64.
        latency_skipped: timings skipped per model (non-finite or negative), (M,) int64.
        active: the model chosen by the last :meth:`select` (None before).
        last_scores: J of every model at the last :meth:`select`, a list of M floats (NaN before).

    Args:
        models: model names, library order, unique; the first is the fallback.
        cfg: the ``[ado]`` section (default settings if None).
        clusters: K >= 1.

    Raises:
        ValueError: empty or repeated model names, a bad K, an unknown latency profile or one that
            lacks a model of the library.
    """

    def __init__(self, models: Sequence[str], cfg: AdoConfig | None = None, *, clusters: int = 1):
        models = tuple(models)
        if not models or not all(isinstance(m, str) and m for m in models):
            raise ValueError(f"models = {list(models)!r}: expected a non-empty list of model names")
        if len(set(models)) != len(models):
            raise ValueError(f"models = {list(models)!r}: names must be unique")
        if isinstance(clusters, bool) or not isinstance(clusters, (int, np.integer)) or clusters < 1:
            raise ValueError(f"clusters = {clusters!r}: expected an integer >= 1")
        self.cfg = cfg if cfg is not None else AdoConfig()
        prof = self.cfg.latency_profile
        if prof != MEASURED:
            if prof not in LATENCY_PROFILES:
                raise ValueError(f"ado.latency_profile = {prof!r}: known: {[MEASURED, *sorted(LATENCY_PROFILES)]}")
            missing = [m for m in models if m not in LATENCY_PROFILES[prof]]
            if missing:
                raise ValueError(f"ado.latency_profile = {prof!r} has no latency for model(s) {missing}; "
                                 f"it covers {sorted(LATENCY_PROFILES[prof])}")
        self.models, self.clusters = models, int(clusters)
        m, k = len(models), self.clusters
        self.E = np.full((m, k), float(self.cfg.initial_error))
        self.V = np.full((m, k), float(self.cfg.initial_variance))
        self.evidence = np.zeros((m, k))
        self.recent = np.zeros((m, k))
        self.skipped = np.zeros(m, np.int64)
        self._weights = _check_weights(self.cfg.alpha, self.cfg.beta, self.cfg.gamma)
        self._score_key, self._scores_mk = None, None  # _score_matrix's cache
        c0 = [LATENCY_PROFILES[prof][n] for n in models] if prof != MEASURED else [math.nan] * m
        self.C = np.array(c0, np.float64)
        self.measured_ms = np.full(m, math.nan)
        self.latency_counts = np.zeros(m, np.int64)
        self.latency_skipped = np.zeros(m, np.int64)
        self.active: str | None = None
        self.last_reason = ""
        self.last_scores = [math.nan] * m
        self._uniform = np.full(k, 1.0 / k)
        self._c_known = False  # every C finite (checked once: C only changes through finite timings)
        self._excluded: dict[str, str] = {}
        self._last_eval = np.full(m, -math.inf)

    # ------------------------------------------------------------------------------------------
    def index(self, model: str) -> int:
        """Library index of a model name (ValueError naming the library if unknown)."""
        try:
            return self.models.index(model)
        except ValueError:
            raise ValueError(f"model {model!r} is not in the library {list(self.models)}") from None

    def competence(self) -> dict[str, np.ndarray]:
        """Copies: ``E``, ``V`` (M, K), ``evidence`` (M, K), ``C`` (M,)."""
        return {"E": self.E.copy(), "V": self.V.copy(), "evidence": self.evidence.copy(), "C": self.C.copy()}

    # ------------------------------------------------------------------------------------------
    def update(self, model: str, errors, weights=None) -> int:
        """EMA update of E and V of one model from window errors (oldest window first).

        Args:
            model: the model that was replayed.
            errors: discounted errors e [m + rad] of its windows, (W,).
            weights: responsibilities P(k | xi) at each window start, (W, K), entries in [0, 1]; None
                gives every cluster weight 1.

        Returns:
            The number of windows applied (the others are counted in :attr:`skipped`).

        Raises:
            ValueError: an unknown model, wrong shapes, or responsibilities outside [0, 1].
        """
        i = self.index(model)
        e = np.asarray(_host(errors), dtype=np.float64)
        if e.ndim != 1:
            raise ValueError(f"errors has shape {e.shape}, expected (W,)")
        k = self.clusters
        if weights is None:
            ok = np.isfinite(e)
            e_ok = e[ok].tolist()
            p_ok = [[1.0] * k] * len(e_ok)
        else:
            p = np.asarray(_host(weights), dtype=np.float64)
            if p.shape != (len(e), k):
                raise ValueError(f"weights has shape {p.shape}, expected (W, K) = ({len(e)}, {k})")
            fin = p[np.isfinite(p)]
            if fin.size and (fin.min() < 0.0 or fin.max() > 1.0 + 1e-6):
                raise ValueError(f"weights must lie in [0, 1] (responsibilities P(k|xi)); got [{fin.min()}, {fin.max()}]")
            ok = np.isfinite(e) & np.isfinite(p).all(axis=1)
            e_ok, p_ok = e[ok].tolist(), p[ok].tolist()
        n_ok = len(e_ok)
        if n_ok < len(e):
            # a window with non-finite responsibilities is refused whole, like a non-finite error
            _log.info("orchestrator: %s: %d of %d windows skipped (non-finite error or responsibilities)",
                      model, len(e) - n_ok, len(e))
            self.skipped[i] += len(e) - n_ok
        if n_ok == 0:
            return 0
        # Eqs. 1-2 window by window in Python floats (a few windows of an M x K table: faster than
        # NumPy's per-call overhead); g = eta P(k | xi) clipped to [0, 1] keeps E a convex combination
        eta, map_eta = self.cfg.eta, self.cfg.cluster_eta
        g_all = [min(eta * pw[k - 1], 1.0) for pw in p_ok]  # the all-terrain column's rate per window
        for c in range(k):
            mean, var, ev, rec = (float(self.E[i, c]), float(self.V[i, c]), float(self.evidence[i, c]),
                                  float(self.recent[i, c]))
            terrain = map_eta > 0.0 and c < k - 1  # a terrain cluster of the competence map (not all terrain)
            for ew, pw, ga in zip(e_ok, p_ok, g_all):
                if terrain:  # the weighted running mean until 1 / map_eta windows' weight, then an EMA
                    g = min(pw[c] * max(map_eta, 1.0 / (ev + pw[c])), 1.0) if ev + pw[c] > 0.0 else 0.0
                else:
                    g = min(eta * pw[c], 1.0)
                mean += g * (ew - mean)  # Eq. 1: (1 - g) E + g e
                d = ew - mean
                var = (1.0 - g) * var + g * d * d  # Eq. 2 with E after Eq. 1
                ev += pw[c]
                rec += ga * (pw[c] - rec)
            self.E[i, c], self.V[i, c], self.evidence[i, c], self.recent[i, c] = mean, var, ev, rec
        return n_ok

    def record_latency(self, model: str, ms: float) -> None:
        """One timing [ms] of a model's cycle on this device: the first sets its EMA, later ones update it.

        With ``latency_profile = "measured"`` the EMA is the C used in J; with a platform profile
        C stays the profile's figure and the EMA is kept for the logs. A non-finite or negative
        timing is skipped and counted in :attr:`latency_skipped`. A model's C changes only through
        its timings: one that overran and was replaced keeps its last C until it is timed again
        (the caller re-times the captured cycles, e.g. at start-up or after a spike).
        """
        i = self.index(model)
        ms = float(ms)
        if not math.isfinite(ms) or ms < 0.0:
            self.latency_skipped[i] += 1
            _log.warning("orchestrator: %s: latency %r ms skipped (not a finite time >= 0)", model, ms)
            return
        if self.latency_counts[i] == 0:
            self.measured_ms[i] = ms
        else:
            a = self.cfg.latency_eta
            self.measured_ms[i] = (1.0 - a) * self.measured_ms[i] + a * ms
        self.latency_counts[i] += 1
        if self.cfg.latency_profile == MEASURED:
            self.C[i] = self.measured_ms[i]

    # ------------------------------------------------------------------------------------------
    def _p(self, p_future) -> np.ndarray:
        k = self.clusters
        if p_future is None:
            return self._uniform
        p = np.asarray(_host(p_future), dtype=np.float64).reshape(-1)
        if p.shape != (k,):
            raise ValueError(f"p_future has shape {p.shape}, expected (K,) = ({k},)")
        if not np.isfinite(p).all() or (p < 0.0).any() or p.sum() <= 0.0:
            raise ValueError(f"p_future = {p.tolist()}: expected finite responsibilities >= 0 with a positive sum")
        return p / p.sum()

    def scores(self, p_future=None) -> np.ndarray:
        """J per model (Eq. 3), (M,) float64; NaN for a model without a latency.

        Args:
            p_future: P(k | xi_future), (K,), normalised here; None = uniform (reactive for K = 1).
        """
        return np.array(self._score_list(p_future))

    def _score_list(self, p_future) -> list[float]:
        alpha, beta, gamma = self._weights
        if p_future is None and self.clusters == 1:  # the reactive score: 3 numbers, no NumPy temporaries
            return [alpha * e + beta * v + gamma * c
                    for e, v, c in zip(self.E[:, 0].tolist(), self.V[:, 0].tolist(), self.C.tolist())]
        return (self._score_matrix() @ self._p(p_future)).tolist()

    def _score_matrix(self) -> np.ndarray:
        """alpha E~ + beta V~ + gamma C per model and cluster, (M, K): recomputed only when E, V, the
        evidence, the recent shares or C changed since the last call (the windows fold in a few
        times a second, the selection runs every cycle)."""
        key = (self.E.tobytes(), self.V.tobytes(), self.evidence.tobytes(), self.recent.tobytes(), self.C.tobytes(),
               self._weights, self.cfg.cluster_prior)
        if key != self._score_key:
            alpha, beta, gamma = self._weights
            E, V = self.cluster_competence()
            self._scores_mk = alpha * E + beta * V + gamma * self.C[:, None]
            self._score_key = key
        return self._scores_mk

    def cluster_competence(self) -> tuple[np.ndarray, np.ndarray]:
        """E and V per model and cluster as the score uses them, (M, K) each.

        With ``ado.cluster_prior`` = n0 > 0 and more than one cluster, each terrain cluster's E and
        V are shrunk by their evidence w (the summed responsibilities of their windows) towards a
        target T_ik that mixes two estimates of a terrain the model knows little of: the
        all-terrain column (the reactive competence: the last ~20 windows), in the share r_ik of
        those windows that started on cluster k (:attr:`recent`), and for the rest the model's
        competence over the run, the evidence-weighted pool of every cluster (the law of total
        variance for V), itself shrunk by n0 towards the all-terrain column while the run has
        little evidence::

            E_i,run = (sum_k w_ik E_ik + n0 E_i,all) / (sum_k w_ik + n0)
            V_i,run = (sum_k w_ik (V_ik + (E_ik - E_i,run)^2) + n0 (V_i,all + (E_i,all - E_i,run)^2)) / (sum_k w_ik + n0)
            T_ik = r_ik E_i,all + (1 - r_ik) E_i,run
            T^V_ik = r_ik V_i,all + (1 - r_ik) V_i,run + r_ik (1 - r_ik) (E_i,all - E_i,run)^2
            E~_ik = (w_ik E_ik + n0 T_ik) / (w_ik + n0)      (V alike with T^V)

        A cluster never driven on scores as the model's competence over the terrain seen so far
        instead of its initial E (an optimism that would send the robot onto new terrain with the
        cheapest model) or the last column's (the last ~20 windows, by construction of another
        terrain at a transition); the cluster the robot has just driven onto tends to the last
        column, so new terrain is not scored as the terrain seen before until the cluster's own
        evidence outweighs n0; with evidence well above n0 a cluster is its own EMA, as in the
        paper's Eq. 3.
        """
        n0 = self.cfg.cluster_prior
        if n0 <= 0.0 or self.clusters == 1:
            return self.E, self.V
        w, r = self.evidence[:, :-1], self.recent[:, :-1]
        Ec, Vc, Ea, Va = self.E[:, :-1], self.V[:, :-1], self.E[:, -1:], self.V[:, -1:]
        # the run: every cluster by its evidence, the all-terrain (last) column by n0
        Er, Vr = _mixture(np.concatenate([w, np.full_like(Ea, n0)], axis=1), self.E, self.V)
        # the target: the all-terrain column in the share r, the run in the rest
        Et, Vt = _mixture(np.stack([r, 1.0 - r], axis=-1), np.stack([Ea, Er], axis=-1), np.stack([Va, Vr], axis=-1))
        Et, Vt = Et[..., 0], Vt[..., 0]
        E, V = self.E.copy(), self.V.copy()
        E[:, :-1] = (w * Ec + n0 * Et) / (w + n0)
        V[:, :-1] = (w * Vc + n0 * Vt) / (w + n0)
        return E, V

    def begin_cycle(self) -> None:
        """Start a control cycle: the exclusions of the previous one are lifted."""
        self._excluded.clear()

    def exclude(self, model: str, why: str) -> None:
        """Exclude a model for the rest of this cycle (it raised, or returned non-finite states)."""
        self.index(model)
        self._excluded[model] = str(why)
        _log.warning("orchestrator: %s excluded this cycle: %s", model, why)

    @property
    def excluded(self) -> dict[str, str]:
        """Models excluded this cycle -> why."""
        return dict(self._excluded)

    def select(self, p_future=None) -> tuple[str, str]:
        """Choose the model of this cycle: argmin J with the tie rule and the safety rules.

        Args:
            p_future: P(k | xi_future), (K,); None = uniform.

        Returns:
            (model name, reason sentence).

        Raises:
            RuntimeError: a model has no latency yet (measured profile, not timed at start-up).
            NoModelAvailable: every model is excluded this cycle.
        """
        j = self._score_list(p_future)
        self.last_scores = j
        C = self.C
        names = self.models
        if not self._c_known:
            unknown = [names[i] for i in range(len(C)) if not math.isfinite(C[i])]
            if unknown:
                raise RuntimeError(f"no inference time for model(s) {unknown}: time each captured cycle at start-up "
                                   "(record_latency) or use a platform latency_profile")
            self._c_known = True
        c = C.tolist()
        jmin = min(j)
        tied = [i for i in range(len(j)) if j[i] <= jmin + _TIE_RTOL * max(1.0, abs(jmin))]
        best = min(tied, key=lambda i: (c[i], i))
        reason = f"argmin J: {names[best]}"
        if len(tied) > 1:
            reason += f"; tie between {[names[i] for i in tied]}, lower C then library order"
        a = names.index(self.active) if self.active is not None else -1
        margin = self.cfg.switch_margin
        if a >= 0 and best != a and margin > 0.0 and j[a] <= j[best] + margin * abs(j[best]):
            best = a  # hysteresis: the active model stays while within the margin of the best
            reason = f"hysteresis: {names[a]} J within {margin:g} of the minimum ({names[tied[0]]})"
        choice = best
        budget = self.cfg.budget_ms
        if c[choice] > budget:
            within = [i for i in range(len(c)) if c[i] <= budget]
            if within:
                choice = min(within, key=lambda i: (c[i], i))
                reason = (f"overrun: {names[best]} C = {c[best]:.3g} ms > budget {budget:.3g} ms; fastest within "
                          f"budget: {names[choice]} ({c[choice]:.3g} ms)")
            else:
                choice = min(range(len(c)), key=lambda i: (c[i], i))
                reason = (f"overrun: no model meets the budget {budget:.3g} ms ({names[best]} C = {c[best]:.3g} ms); "
                          f"fastest: {names[choice]} ({c[choice]:.3g} ms)")
            _log.warning("orchestrator: %s", reason)
        if self._excluded and names[choice] in self._excluded:
            out = names[choice]
            free = [i for i in range(len(names)) if names[i] not in self._excluded]
            if not free:
                raise NoModelAvailable(f"every model is excluded this cycle: {self._excluded}")
            choice = 0 if 0 in free else min(free, key=lambda i: (c[i], i))
            reason = f"{out} excluded ({self._excluded[out]}); fallback: {names[choice]}"
            _log.warning("orchestrator: %s", reason)
        if a >= 0 and choice != a:
            reason += " (J: " + ", ".join(f"{n} {j[i]:.4g}" for i, n in enumerate(names)) + ")"
            _log.info("orchestrator: switch %s -> %s: %s", self.active, names[choice], reason)
        self.active, self.last_reason = names[choice], reason
        return names[choice], reason

    def due(self, t: float, *, active: str | None = None) -> list[str]:
        """Models to replay at time ``t`` [s], and book them as evaluated at ``t``.

        The active model is due every call (the control rate); an inactive one once
        ``1 / ado.inactive_rate_hz`` has passed since its last evaluation.

        Args:
            t: current time [s].
            active: the active model (default :attr:`active`).
        """
        active = self.active if active is None else active
        a = self.index(active) if active is not None else -1
        period = 1.0 / self.cfg.inactive_rate_hz
        out = []
        for i, n in enumerate(self.models):
            if i == a or t - self._last_eval[i] >= period - 1e-9:
                self._last_eval[i] = t
                out.append(n)
        return out

    # ------------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the competence map to a JSON file (E, V, evidence per model and cluster; C for the record).

        Latencies are not loaded back (:meth:`load`): they belong to the device and profile of a run.
        """
        comp = self.competence()
        data = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "models": list(self.models),
            "clusters": self.clusters,
            "lam": self.cfg.lam,
            "window_steps": self.cfg.window_steps,
            "E": comp["E"].tolist(),
            "V": comp["V"].tolist(),
            "evidence": comp["evidence"].tolist(),
            "skipped": self.skipped.astype(int).tolist(),
            "latency_profile": self.cfg.latency_profile,
            "C_ms": [None if not math.isfinite(c) else float(c) for c in comp["C"]],
        }
        path = Path(path)
        path.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path, models: Sequence[str], cfg: AdoConfig | None = None) -> Orchestrator:
        """An orchestrator whose E, V and evidence come from a competence file (prior knowledge).

        The file's models must be the library's (any order; rows are put in library order), and
        its discount ``lam`` and window length ``window_steps`` those of ``cfg`` (errors under
        another definition are not comparable). C starts as for a new orchestrator.

        Raises:
            FileNotFoundError: no such file.
            CompetenceFileError: not JSON, a missing or malformed field (named), another model set,
                or another error definition.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"competence file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CompetenceFileError(f"{path}: not a valid JSON competence file: {e}") from None

        def bad(msg: str):
            return CompetenceFileError(f"{path}: {msg}")

        if not isinstance(data, dict):
            raise bad(f"expected a JSON object, got {type(data).__name__}")
        for key in ("format", "version", "models", "clusters", "lam", "window_steps", "E", "V", "evidence"):
            if key not in data:
                raise bad(f"missing field {key!r}")
        if data["format"] != FILE_FORMAT:
            raise bad(f"field 'format' = {data['format']!r}, expected {FILE_FORMAT!r}")
        if data["version"] != FILE_VERSION:
            raise bad(f"field 'version' = {data['version']!r}, expected {FILE_VERSION}")
        names = data["models"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
            raise bad(f"field 'models' = {names!r}: expected a list of distinct model names")
        models = tuple(models)
        if set(names) != set(models):
            raise bad(f"the file holds models {names}, the library is {list(models)}")
        k = data["clusters"]
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise bad(f"field 'clusters' = {k!r}: expected an integer >= 1")
        orch = cls(models, cfg, clusters=k)
        for key, want in (("lam", orch.cfg.lam), ("window_steps", orch.cfg.window_steps)):
            got = data[key]
            if isinstance(got, bool) or not isinstance(got, (int, float)) or not math.isclose(float(got), float(want), rel_tol=1e-12):
                raise bad(f"field {key!r} = {got!r}, but ado.{key} = {want!r}: errors of another definition")
        order = [names.index(m) for m in models]
        arrays = {}
        for key, dtype in (("E", np.float64), ("V", np.float64), ("evidence", np.float64)):
            try:
                a = np.array(data[key], dtype=dtype)
            except (TypeError, ValueError):
                raise bad(f"field {key!r}: expected a {len(names)} x {k} array of numbers") from None
            if a.shape != (len(names), k):
                raise bad(f"field {key!r} has shape {a.shape}, expected (models, clusters) = ({len(names)}, {k})")
            if not np.isfinite(a).all() or (a < 0).any():
                raise bad(f"field {key!r} holds non-finite or negative values")
            arrays[key] = a[order]
        orch.E[:] = arrays["E"]
        orch.V[:] = arrays["V"]
        orch.evidence[:] = arrays["evidence"]
        return orch

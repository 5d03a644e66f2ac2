"""Offline tuning of the selection weights (alpha, beta, gamma) of ADO (paper Sec. VI-B, Table I, Fig. 4a).

A recorded drive (``run.mcap`` of ``ado-warp sim``) is replayed **counterfactually**: the executed
commands go through every model of the library, whichever model drove, so one log serves every
weight setting. Three stages:

1. :func:`replay_errors`: the discounted error e [m + rad] (:mod:`ado_warp.metrics`, computed by
   :func:`ado_warp.kernels.competence.discounted_errors`) of every model on every window of
   ``ado.window_steps`` model steps of ``mppi.dt`` that starts at a recorded cycle (every
   ``stride`` cycles), the windows cut by :meth:`ado_warp.history.History.windows` exactly as
   the online replay cuts them. **Terrain**: the course's true terrain grid that the log holds
   on ``/terrain`` (the whole course, no unknown cells), not the planner's camera map of that
   moment, so e measures the model, not the map.
2. :func:`simulate`: one :class:`ado_warp.orchestrator.Orchestrator` per weight setting driven
   through the table as online (:class:`ado_warp.ado.ReactiveADO`): at each decision time (the
   cycle at which a window is complete) the due models (:meth:`Orchestrator.due`: the active one
   every decision, the others at ``ado.inactive_rate_hz``) fold in the errors of their windows
   not yet seen, oldest first (:meth:`Orchestrator.update`), then :meth:`Orchestrator.select` chooses
   (J = alpha E + beta V + gamma C, the tie and budget rules). The choice is **scored** by the
   error of the chosen model on the window it will drive: the one that starts at the decision
   time (:attr:`ErrorTable.drive`), never one it has already seen.
3. :func:`sweep`: every point of a grid, its mean e and mean C of the selected models, and the
   Pareto-optimal points (no other point has both a lower-or-equal e and C, one strictly lower);
   :func:`knee` picks the Pareto point nearest the utopia point (min e, min C) after scaling both
   axes to [0, 1] over the front.

Imports: numpy, warp, the config, the history, the orchestrator, the kernels, the metrics, the
run-log readers; the models and the terrain map where used.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ado_warp.config import AdoConfig, Config, make_config, make_section
from ado_warp.history import TIME_TOL
from ado_warp.state import NU

__all__ = [
    "DEFAULT_GRID",
    "CSV_FIELDS",
    "ErrorTable",
    "SimResult",
    "applied_commands",
    "config_from_run",
    "knee",
    "pareto_front",
    "pareto_table",
    "plot_sweep",
    "replay_errors",
    "simulate",
    "sweep",
    "write_outputs",
]

DEFAULT_GRID: dict[str, tuple[float, ...]] = {
    "alpha": (0.25, 0.5, 1.0, 2.0),
    "beta": (0.0, 1.0, 3.0),
    "gamma": (0.0, 0.005, 0.01, 0.02, 0.05),
}
"""The coarse grid of ``scripts/sweep_ado.py``: alpha [1/(m+rad)], beta [1/(m+rad)^2], gamma [1/ms]."""


@dataclass
class ErrorTable:
    """Counterfactual errors of a model library on the windows of one drive.

    Attributes:
        models: model names, library order (the first is the fallback M1).
        e: discounted error of model i on window w [m + rad], (M, W) float64, windows oldest
            first; NaN for a window that does not fit or reads a non-finite record.
        t_known: time [s] at which window w is complete (its last boundary, rounded up to the
            next record), (W,) float64, non-decreasing: the decision time of step w.
        drive: index of the window that starts at decision time ``t_known[w]`` (the window the
            model chosen then drives), (W,) int64; -1 where the log ends before it does.
        t0: start time [s] of each window, (W,) float64.
        terrain: "course" (the true grid of ``/terrain``) or "synthetic".
    """

    models: tuple[str, ...]
    e: np.ndarray
    t_known: np.ndarray
    drive: np.ndarray
    t0: np.ndarray = field(default=None)
    terrain: str = "course"

    def __post_init__(self):
        self.models = tuple(self.models)
        self.e = np.asarray(self.e, np.float64)
        if self.e.ndim != 2 or self.e.shape[0] != len(self.models):
            raise ValueError(f"e has shape {self.e.shape}, expected (models, windows) = ({len(self.models)}, W)")
        w = self.e.shape[1]
        self.t_known = np.asarray(self.t_known, np.float64).reshape(-1)
        self.drive = np.asarray(self.drive, np.int64).reshape(-1)
        if self.t0 is None:
            self.t0 = self.t_known.copy()
        self.t0 = np.asarray(self.t0, np.float64).reshape(-1)
        for name in ("t_known", "drive", "t0"):
            if getattr(self, name).shape != (w,):
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected (W,) = ({w},)")
        if w and (not np.isfinite(self.t_known).all() or (np.diff(self.t_known) < 0).any()):
            raise ValueError("t_known must be finite and non-decreasing (decision times, oldest first)")
        if ((self.drive < -1) | (self.drive >= w)).any():
            raise ValueError(f"drive holds indices outside [-1, {w - 1}]")

    @classmethod
    def from_cycles(cls, errors: Mapping[str, Sequence[float]], rate_hz: float = 50.0, *, lag: int = 0) -> ErrorTable:
        """A table of hand-made errors, one window per cycle of ``rate_hz``.

        Window c is known at cycle c (t = c / rate_hz); the decision at cycle c is scored on
        window c + lag (lag = 0: the window just completed).

        Args:
            errors: model name -> e per cycle [m + rad], all of one length W.
            rate_hz: cycle rate [Hz].
            lag: windows between a decision and the window it is scored on (>= 0).
        """
        names = list(errors)
        e = np.array([np.asarray(errors[n], np.float64) for n in names])
        w = e.shape[1]
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"lag = {lag!r}: expected an integer >= 0 (windows)")
        idx = np.arange(w)
        drive = np.where(idx + lag < w, idx + lag, -1)
        return cls(tuple(names), e, idx / float(rate_hz), drive, terrain="synthetic")

    def __len__(self) -> int:
        return self.e.shape[1]


@dataclass
class SimResult:
    """One weight setting simulated over an :class:`ErrorTable`.

    Attributes:
        selected: library index of the model chosen at each decision, (W,) int64.
        e_mean: mean e [m + rad] of the chosen models on the windows they drive (scored decisions).
        C_mean: mean C [ms] of the chosen models over the same decisions.
        scored: decisions scored (a driven window in the log on which every model's e is finite).
        switches: changes of the chosen model between consecutive decisions.
        share: model name -> fraction of the scored decisions it was chosen at.
    """

    selected: np.ndarray
    e_mean: float
    C_mean: float
    scored: int
    switches: int
    share: dict[str, float]


# ----------------------------------------------------------------------------------------------
# stage 1: counterfactual errors of a recorded drive


def config_from_run(run_mcap: str | Path) -> Config:
    """The :class:`Config` a run was driven with, from its MCAP metadata (``config.<section>.<field>``).

    Fields the log lacks keep their defaults; a log without any config gives the defaults.
    """
    import json

    from ado_warp.mcap_log import read_run

    meta = read_run(run_mcap)["metadata"]
    sections: dict[str, dict] = {}
    for key, text in meta.items():
        parts = key.split(".")
        if len(parts) != 3 or parts[0] != "config":
            continue
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        sections.setdefault(parts[1], {})[parts[2]] = value
    known = {s: {k: v for k, v in d.items() if k in getattr(Config(), s).__dataclass_fields__}
             for s, d in sections.items() if hasattr(Config(), s)}
    return make_config(**known)


def applied_commands(state_times: np.ndarray, command_times: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """The command applied over each cycle [t_c, t_{c+1}), from the logged commands.

    ``ado-warp sim`` logs each command at the time it reaches the car (cycle start + loop
    latency) and holds it until the next one arrives (zero-order hold; standstill, (0, 0), before
    the first). The result is the time average of that signal over each cycle, as the stack's
    history records it (:meth:`ado_warp.stack.ControlStack.set_applied`); the last record gets
    the command in effect at its time.

    Args:
        state_times: record (cycle) times [s], (N,), increasing.
        command_times: arrival times of the commands [s], (Nu,), non-decreasing.
        commands: (Nu, NU) (speed [m/s], steer [rad]).

    Returns:
        (N, NU) float64.
    """
    ts = np.asarray(state_times, np.float64)
    tu = np.asarray(command_times, np.float64)
    u = np.asarray(commands, np.float64).reshape(-1, NU)
    # breakpoints of the held signal: value vals[j] on [knots[j], knots[j+1])
    knots = np.concatenate([[-np.inf], tu])
    vals = np.concatenate([np.zeros((1, NU)), u])

    def integral(t):  # integral of the held signal from ts[0] to t, per component
        t = np.asarray(t, np.float64)
        lo = np.maximum(knots[:, None], ts[0])
        hi = np.minimum(np.append(knots[1:], np.inf)[:, None], t[None, :])
        span = np.clip(hi - lo, 0.0, None)  # (J, T)
        return span.T @ vals

    out = np.empty((len(ts), NU))
    if len(ts) > 1:
        f = integral(ts)
        out[:-1] = (f[1:] - f[:-1]) / np.diff(ts)[:, None]
    j = int(np.searchsorted(knots, ts[-1] + TIME_TOL, side="right")) - 1
    out[-1] = vals[j]
    return out


def replay_errors(run_mcap: str | Path, cfg: Config | None, models: Sequence[str], *, device=None,
                  stride: int = 1, weights: Mapping[str, str] | None = None) -> ErrorTable:
    """Counterfactual errors of every model on every window of a recorded drive.

    The records are the logged states (``/state``, the pose estimate at each cycle start) with
    the applied command of each cycle (:func:`applied_commands`), put into a
    :class:`ado_warp.history.History`; the windows (``ado.window_steps`` steps of ``mppi.dt``,
    one starting every ``stride`` records) are its :meth:`~ado_warp.history.History.windows`.
    Each model rolls them out from the recorded start states (one row per window) on the
    course's **true terrain grid** logged on ``/terrain`` (:func:`ado_warp.replay.grid_terrain`),
    not on the planner's camera map.

    Args:
        run_mcap: a ``run.mcap`` written by ``ado-warp sim``.
        cfg: settings (vehicle, ``mppi.dt``, ``ado.window_steps``, ``ado.lam``); None = the run's own
            (:func:`config_from_run`).
        models: model names of the library (e.g. ("m1", "m2", "m3")), the first the fallback.
        device: Warp device of the replay (None = Warp's default).
        stride: records between window starts (1 = a window at every cycle).
        weights: model name -> weights file for :func:`ado_warp.models.make_model` (default: shipped).

    Returns:
        :class:`ErrorTable` with ``terrain = "course"``.

    Raises:
        ValueError: a bad stride, no model, a log without states, commands or ``/terrain``, or a
            drive shorter than one window.
    """
    import warp as wp

    from ado_warp.history import History
    from ado_warp.mcap_log import commands, grids, states
    from ado_warp.models import make_model
    from ado_warp.replay import REPLAY_CHUNK, WindowScorer, grid_terrain

    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride = {stride!r}: expected an integer >= 1 (records)")
    models = tuple(models)
    if not models:
        raise ValueError("models = []: name at least one model")
    cfg = config_from_run(run_mcap) if cfg is None else cfg
    ts, xs = states(run_mcap)
    tu, us = commands(run_mcap)
    if len(ts) < 2 or len(tu) == 0:
        raise ValueError(f"{run_mcap}: {len(ts)} states and {len(tu)} commands; a replay needs a drive")
    keep = np.concatenate([[True], np.diff(ts) > TIME_TOL])  # the final state may repeat the last cycle time
    ts, xs = ts[keep], xs[keep]
    terr = grids(run_mcap, "/terrain")
    if not terr:
        raise ValueError(f"{run_mcap}: no /terrain grid (the course's true terrain) in the log")
    _, origin, res, layers = terr[0]
    if "elevation" not in layers:
        raise ValueError(f"{run_mcap}: /terrain has fields {sorted(layers)}, no 'elevation'")
    d = wp.get_device(device)
    n, dt = int(cfg.ado.window_steps), float(cfg.mppi.dt)
    u = applied_commands(ts, tu, us)
    hist = History(len(ts), xi_dim=1, device=d)
    for t, x, c in zip(ts, xs, u):
        hist.append(float(t), x, c, 0, 0.0)
    count = hist.available(n, dt, stride=stride)
    if count == 0:
        raise ValueError(f"{run_mcap}: the drive ({ts[-1] - ts[0]:.2f} s) is shorter than one window "
                         f"({n} steps of {dt} s)")
    win = hist.windows(n, dt, count, stride=stride)
    terrain = grid_terrain((layers["elevation"], origin, res), cfg.vehicle, device=d)
    valid = win.valid.numpy().astype(bool)
    e = np.full((len(models), count), np.nan)
    for i, name in enumerate(models):
        opts = {"weights": weights[name]} if weights and name in weights else {}
        scorer = WindowScorer(make_model(name, cfg.vehicle, dt=dt, device=d, **opts), min(REPLAY_CHUNK, count), n,
                              cfg.ado.lam, device=d)
        for a in range(0, count, REPLAY_CHUNK):
            b = min(a + REPLAY_CHUNK, count)
            _, out = scorer.run(win.x0[a:b], win.controls[a:b], terrain, win.truth[a:b])  # the windows stay on the device
            e[i, a:b] = out.numpy()
    e[:, ~valid] = np.nan
    t0 = win.t0.numpy().astype(np.float64)
    # an invalid window has t0 = NaN: give it its start record's time so the times stay ordered
    last = int(np.searchsorted(ts, ts[-1] - n * dt + TIME_TOL, side="right")) - 1
    starts = last - (count - 1 - np.arange(count)) * stride
    t0 = np.where(np.isfinite(t0), t0, ts[np.clip(starts, 0, None)])
    t_end = t0 + n * dt
    t_known = ts[np.minimum(np.searchsorted(ts, t_end - TIME_TOL, side="left"), len(ts) - 1)]
    j = np.searchsorted(t0, t_known - TIME_TOL, side="left")
    drive = np.where(j < count, j, -1)
    return ErrorTable(models, e, t_known, drive, t0=t0, terrain="course")


# ----------------------------------------------------------------------------------------------
# stage 2: the orchestrator driven through the table


def _ado(base: AdoConfig | None, **values) -> AdoConfig:
    return make_section("ado", values, base=base if base is not None else AdoConfig())


def _costs(C, models: Sequence[str]) -> np.ndarray:
    if isinstance(C, Mapping):
        missing = [m for m in models if m not in C]
        if missing:
            raise ValueError(f"C has no inference time for model(s) {missing}")
        c = np.array([float(C[m]) for m in models])
    else:
        c = np.asarray(C, np.float64).reshape(-1)
        if c.shape != (len(models),):
            raise ValueError(f"C has shape {c.shape}, expected (models,) = ({len(models)},)")
    if not np.isfinite(c).all() or (c < 0).any():
        raise ValueError(f"C = {c.tolist()}: inference times must be finite and >= 0 [ms]")
    return c


def simulate(errors: ErrorTable, C, alpha: float, beta: float, gamma: float, eta: float | None = None, *,
             ado: AdoConfig | None = None) -> SimResult:
    """Drive one :class:`~ado_warp.orchestrator.Orchestrator` through an error table (see the module docstring).

    C enters as the orchestrator's measured latency (one :meth:`Orchestrator.record_latency` per
    model), so J uses exactly these figures; the budget rule (``ado.budget_ms``) applies as online.

    Args:
        errors: the table (:func:`replay_errors` or :meth:`ErrorTable.from_cycles`).
        C: inference time per model [ms]: a mapping name -> ms, or (M,) in library order.
        alpha: weight of E [1/(m+rad)].
        beta: weight of V [1/(m+rad)^2].
        gamma: weight of C [1/ms].
        eta: EMA learning rate (default ``ado.eta``).
        ado: the other ``[ado]`` settings (``inactive_rate_hz``, ``budget_ms``, initial E and V);
            default :class:`AdoConfig`.

    Returns:
        :class:`SimResult`; with no scored decision e_mean and C_mean are NaN.
    """
    from ado_warp.orchestrator import MEASURED, Orchestrator

    models = errors.models
    c = _costs(C, models)
    vals = {"alpha": alpha, "beta": beta, "gamma": gamma, "latency_profile": MEASURED}
    if eta is not None:
        vals["eta"] = eta
    cfg = _ado(ado, **vals)
    orch = Orchestrator(models, cfg)
    for name, ms in zip(models, c):
        orch.record_latency(name, float(ms))
    w = len(errors)
    seen = np.full(len(models), -1)
    selected = np.empty(w, np.int64)
    for k in range(w):
        t = float(errors.t_known[k])
        orch.begin_cycle()
        if orch.active is None:
            due = list(models)
            orch.due(t)
        else:
            due = orch.due(t)
        for name in due:
            i = orch.index(name)
            if seen[i] < k:
                orch.update(name, errors.e[i, seen[i] + 1 : k + 1])
                seen[i] = k
        name, _ = orch.select()
        selected[k] = orch.index(name)
    scored_e, scored_c, chosen = [], [], []
    for k in range(w):
        j = errors.drive[k]
        # scored where every model's e on the driven window is finite: the same windows at every grid point
        if j < 0 or not np.isfinite(errors.e[:, j]).all():
            continue
        scored_e.append(errors.e[selected[k], j])
        scored_c.append(c[selected[k]])
        chosen.append(selected[k])
    chosen = np.asarray(chosen, np.int64)
    share = {m: (float((chosen == i).mean()) if len(chosen) else math.nan) for i, m in enumerate(models)}
    return SimResult(
        selected=selected,
        e_mean=float(np.mean(scored_e)) if scored_e else math.nan,
        C_mean=float(np.mean(scored_c)) if scored_c else math.nan,
        scored=len(scored_e),
        switches=int((np.diff(selected) != 0).sum()) if w > 1 else 0,
        share=share,
    )


# ----------------------------------------------------------------------------------------------
# stage 3: the grid and its Pareto front


def pareto_front(points: np.ndarray) -> np.ndarray:
    """Mask of the non-dominated points when minimising every column: (P, D) -> (P,) bool.

    Point p is dominated when another point is <= in every column and < in one. Points with a
    non-finite entry are never on the front; equal points are all kept.
    """
    pts = np.asarray(points, np.float64)
    ok = np.isfinite(pts).all(axis=1)
    front = ok.copy()
    for p in np.flatnonzero(ok):
        other = pts[ok]
        dominated = (other <= pts[p]).all(axis=1) & (other < pts[p]).any(axis=1)
        front[p] = not dominated.any()
    return front


def knee(rows: Sequence[Mapping], front: Sequence[int]) -> int | None:
    """Index (into ``rows``) of the Pareto point nearest the utopia point (min e, min C).

    e and C are scaled to [0, 1] over the front (an axis of zero span counts 0), the distance is
    Euclidean; ties go to the lower e, then the earlier row. None for an empty front.
    """
    front = list(front)
    if not front:
        return None
    e = np.array([rows[i]["e_mean"] for i in front])
    c = np.array([rows[i]["C_mean"] for i in front])

    def scale(a):
        span = a.max() - a.min()
        return (a - a.min()) / span if span > 0 else np.zeros_like(a)

    dist = np.hypot(scale(e), scale(c))
    order = sorted(range(len(front)), key=lambda j: (round(float(dist[j]), 12), e[j], front[j]))
    return front[order[0]]


def sweep(errors: ErrorTable | Sequence[ErrorTable], C, grid: Mapping[str, Sequence[float]] | None = None, *,
          eta: float | None = None, ado: AdoConfig | None = None) -> dict:
    """:func:`simulate` every (alpha, beta, gamma[, switch_margin]) of a grid over one or several
    drives; the rows, the Pareto front and the knee.

    Over several drives (one :class:`ErrorTable` each, the same model library) each grid point is
    simulated on every drive and its figures pooled over all scored decisions: e_mean and C_mean
    are the means over the decisions of all drives (a long drive weighs more), ``switches`` the sum.

    Args:
        errors: the error table, or a sequence of them.
        C: inference time per model [ms] (mapping or (M,)).
        grid: ``{"alpha": [...], "beta": [...], "gamma": [...]}`` and optionally ``"switch_margin"``
            (default :data:`DEFAULT_GRID`; the margin defaults to ``ado.switch_margin``).
        eta: EMA learning rate (default ``ado.eta``).
        ado: the other ``[ado]`` settings.

    Returns:
        ``rows``: one dict per grid point (alpha, beta, gamma, switch_margin, e_mean [m+rad],
        C_mean [ms], scored, switches, ``share_<model>``, ``pareto`` bool), in grid order (alpha
        outermost); ``pareto``: indices of the Pareto rows sorted by C_mean; ``knee``: the index of
        :func:`knee`; ``fixed``: per model the mean e and C of driving it alone, scored on the
        same windows as the sweep's rows (the windows a decision drives); ``drives``: the number of
        tables.
    """
    tables = [errors] if isinstance(errors, ErrorTable) else list(errors)
    if not tables:
        raise ValueError("errors: need at least one error table")
    models = tables[0].models
    for t in tables[1:]:
        if t.models != models:
            raise ValueError(f"error tables of different model libraries: {list(models)} and {list(t.models)}")
    grid = dict(DEFAULT_GRID if grid is None else grid)
    for key in ("alpha", "beta", "gamma"):
        if key not in grid or len(grid[key]) == 0:
            raise ValueError(f"grid[{key!r}] is missing or empty")
    base = ado if ado is not None else AdoConfig()
    margins = tuple(grid.get("switch_margin", (base.switch_margin,)))
    c = _costs(C, models)
    rows = []
    for a, b, g, m in itertools.product(grid["alpha"], grid["beta"], grid["gamma"], margins):
        cfg = _ado(base, switch_margin=float(m))
        runs = [simulate(t, c, a, b, g, eta, ado=cfg) for t in tables]
        n = sum(r.scored for r in runs)

        def pooled(key):
            return float(sum(getattr(r, key) * r.scored for r in runs if r.scored) / n) if n else math.nan

        row = {"alpha": float(a), "beta": float(b), "gamma": float(g), "switch_margin": float(m),
               "e_mean": pooled("e_mean"), "C_mean": pooled("C_mean"), "scored": n,
               "switches": sum(r.switches for r in runs)}
        row.update({f"share_{name}": (float(sum(r.share[name] * r.scored for r in runs if r.scored) / n) if n else math.nan)
                    for name in models})
        rows.append(row)
    mask = pareto_front(np.array([[r["e_mean"], r["C_mean"]] for r in rows]))
    for r, p in zip(rows, mask):
        r["pareto"] = bool(p)
    front = sorted(np.flatnonzero(mask).tolist(), key=lambda i: (rows[i]["C_mean"], rows[i]["e_mean"], i))
    fixed = {}
    for i, name in enumerate(models):
        evs = []
        for t in tables:
            drive = t.drive[t.drive >= 0]
            if len(drive):
                ok = np.isfinite(t.e[:, drive]).all(axis=0)
                evs.append(t.e[i, drive][ok])
        ev = np.concatenate(evs) if evs else np.zeros(0)
        fixed[name] = {"e_mean": float(ev.mean()) if len(ev) else math.nan, "C_mean": float(c[i])}
    return {"rows": rows, "pareto": front, "knee": knee(rows, front), "fixed": fixed, "drives": len(tables)}


# ----------------------------------------------------------------------------------------------
# outputs: table, files and the Pareto plot

CSV_FIELDS = ("alpha", "beta", "gamma", "switch_margin", "e_mean", "C_mean", "scored", "switches", "pareto")
"""Leading columns of ``sweep.csv`` (the ``share_<model>`` columns follow)."""


def pareto_table(result: Mapping, defaults: Mapping[str, float] | None = None) -> str:
    """Markdown table of the Pareto rows (by C), the knee marked; the defaults' row and the fixed models below.

    Pareto rows with the same (e, C) are one line (the knee's, else the first in grid order) that
    counts the others.
    """
    rows = result["rows"]
    shares = [k for k in rows[0] if k.startswith("share_")] if rows else []
    head = ["alpha", "beta", "gamma", "margin", "e mean [m+rad]", "C mean [ms]", "switches", *[s[6:] for s in shares], ""]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def line(r, tag):
        cells = [f"{r['alpha']:g}", f"{r['beta']:g}", f"{r['gamma']:g}", f"{r.get('switch_margin', 0.0):g}",
                 f"{r['e_mean']:.4f}", f"{r['C_mean']:.2f}",
                 str(r["switches"]), *[f"{100 * r[s]:.0f}%" for s in shares], tag]
        return "| " + " | ".join(cells) + " |"

    # Pareto rows of the same (e, C) (e.g. every setting that keeps M1 throughout) share one line
    groups: list[list[int]] = []
    for i in result["pareto"]:
        if groups and (rows[groups[-1][0]]["e_mean"], rows[groups[-1][0]]["C_mean"]) == (rows[i]["e_mean"], rows[i]["C_mean"]):
            groups[-1].append(i)
        else:
            groups.append([i])
    for g in groups:
        first = result["knee"] if result["knee"] in g else g[0]
        tag = "knee" if result["knee"] in g else ""
        if len(g) > 1:
            tag = (tag + "; " if tag else "") + f"+{len(g) - 1} settings with the same e and C"
        lines.append(line(rows[first], tag))
    if defaults is not None:
        for i, r in enumerate(rows):
            if all(math.isclose(r.get(k, 0.0), float(defaults[k]), rel_tol=1e-12, abs_tol=1e-15) for k in defaults):
                lines.append(line(r, "defaults" + (" (on the front)" if r["pareto"] else " (dominated)")))
    for m, f in result["fixed"].items():
        lines.append(f"| {m} alone | | | | {f['e_mean']:.4f} | {f['C_mean']:.2f} | 0 |" + " |" * len(shares) + " fixed |")
    return "\n".join(lines)


def plot_sweep(result: Mapping, path: str | Path, *, defaults: Mapping[str, float] | None = None,
               title: str = "") -> Path:
    """Mean C [ms] vs mean e [m + rad] of every grid point (grey), the Pareto front (red, joined),
    the knee (ringed), the defaults (blue square) and each model driven alone (labelled); OpenCV PNG."""
    import cv2

    rows = result["rows"]
    w, h, left, right, ytop, ybot = 760, 480, 80, 40, 50, 60
    img = np.full((h, w, 3), 255, np.uint8)
    pts = [(r["C_mean"], r["e_mean"]) for r in rows if math.isfinite(r["C_mean"]) and math.isfinite(r["e_mean"])]
    pts += [(f["C_mean"], f["e_mean"]) for f in result["fixed"].values() if math.isfinite(f["e_mean"])]
    font = cv2.FONT_HERSHEY_SIMPLEX

    def text(s, org, scale=0.42, color=(0, 0, 0)):
        cv2.putText(img, s, (int(org[0]), int(org[1])), font, scale, color, 1, cv2.LINE_AA)

    if not pts:
        cv2.imwrite(str(path), img)
        return Path(path)
    cs, es = [p[0] for p in pts], [p[1] for p in pts]
    c0, c1 = 0.0, max(cs) * 1.08 or 1.0
    e0, e1 = min(es) * 0.95, max(es) * 1.05
    if e1 <= e0:
        e0, e1 = e0 - 0.01, e1 + 0.01
    pw, ph = w - left - right, h - ytop - ybot

    def px(c, e):
        return (int(round(left + pw * (c - c0) / (c1 - c0))), int(round(ytop + ph * (1.0 - (e - e0) / (e1 - e0)))))

    for i in range(6):
        c = c0 + (c1 - c0) * i / 5
        x, _ = px(c, e0)
        cv2.line(img, (x, ytop), (x, h - ybot), (225, 225, 225), 1)
        text(f"{c:.1f}", (x - 12, h - ybot + 18))
        e = e0 + (e1 - e0) * i / 5
        _, y = px(c0, e)
        cv2.line(img, (left, y), (left + pw, y), (225, 225, 225), 1)
        text(f"{e:.3f}", (left - 52, y + 4))
    cv2.rectangle(img, (left, ytop), (left + pw, h - ybot), (0, 0, 0), 1)
    for r in rows:
        if math.isfinite(r["e_mean"]) and math.isfinite(r["C_mean"]):
            cv2.circle(img, px(r["C_mean"], r["e_mean"]), 4, (170, 170, 170), -1, cv2.LINE_AA)
    front = [rows[i] for i in result["pareto"]]
    for a, b in zip(front[:-1], front[1:]):
        cv2.line(img, px(a["C_mean"], a["e_mean"]), px(b["C_mean"], b["e_mean"]), (0, 0, 200), 1, cv2.LINE_AA)
    for r in front:
        cv2.circle(img, px(r["C_mean"], r["e_mean"]), 5, (0, 0, 200), -1, cv2.LINE_AA)
    if result["knee"] is not None:
        r = rows[result["knee"]]
        p = px(r["C_mean"], r["e_mean"])
        cv2.circle(img, p, 10, (0, 0, 0), 2, cv2.LINE_AA)
        text(f"knee a={r['alpha']:g} b={r['beta']:g} g={r['gamma']:g}", (p[0] + 12, p[1] - 10))
    if defaults is not None:
        for r in rows:
            if all(math.isclose(r.get(k, 0.0), float(defaults[k]), rel_tol=1e-12, abs_tol=1e-15) for k in defaults):
                x, y = px(r["C_mean"], r["e_mean"])
                cv2.rectangle(img, (x - 6, y - 6), (x + 6, y + 6), (200, 80, 0), 2)
                text("defaults", (x + 9, y + 16), 0.42, (200, 80, 0))
    for m, f in result["fixed"].items():
        if math.isfinite(f["e_mean"]):
            x, y = px(f["C_mean"], f["e_mean"])
            cv2.drawMarker(img, (x, y), (0, 120, 0), cv2.MARKER_TILTED_CROSS, 10, 2)
            text(f"{m.upper()} alone", (x + 8, y - 6), 0.42, (0, 120, 0))
    text(title or "ADO weight sweep: mean C vs mean e of the selected models", (left, 24), 0.5)
    text("mean inference time C of the selected models [ms]", (left + pw // 2 - 190, h - 18), 0.45)
    text("e", (20, ytop + ph // 2), 0.5)
    path = Path(path)
    cv2.imwrite(str(path), img)
    return path


def write_outputs(result: Mapping, out_dir: str | Path, *, settings: Mapping | None = None,
                  defaults: Mapping[str, float] | None = None) -> dict[str, Path]:
    """``sweep.csv`` (every grid point), ``sweep.json`` (rows, Pareto indices, knee, fixed models,
    settings) and ``sweep_pareto.png`` into ``out_dir``; returns their paths by kind."""
    import csv
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = result["rows"]
    fields = list(CSV_FIELDS) + [k for k in (rows[0] if rows else {}) if k not in CSV_FIELDS]
    with open(out / "sweep.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=fields)
        wr.writeheader()
        wr.writerows(rows)

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    doc = {"settings": dict(settings or {}), "defaults": dict(defaults) if defaults else None, **result}
    (out / "sweep.json").write_text(json.dumps(clean(doc), indent=1, allow_nan=False) + "\n")
    png = plot_sweep(result, out / "sweep_pareto.png", defaults=defaults)
    return {"csv": out / "sweep.csv", "json": out / "sweep.json", "png": png}

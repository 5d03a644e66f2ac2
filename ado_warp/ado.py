"""Reactive Adaptive Dynamics Orchestration (paper Sec. IV-A): counterfactual replay of the recent
driving through every model, competence learning and the per-cycle model choice.

:class:`ReactiveADO` is a :class:`ado_warp.stack.ModelChooser` with two calls per control cycle:

* :meth:`ReactiveADO.choose`, on the cycle's critical path (before the MPPI cycle): picks up the
  model selected at the end of the previous cycle's ``after_cycle``
  (:meth:`~ado_warp.orchestrator.Orchestrator.select`: J = alpha E + beta V + gamma C, argmin,
  tie, hysteresis, overrun and exclusion rules, host arithmetic only); its inputs (competence,
  latencies, exclusions from failed replays, the terrain ahead of the last nominal) do not
  change between the two calls, so the choice is the same as if it were made here.
* :meth:`ReactiveADO.after_cycle`, once the command is out (the stack calls it after the MPPI
  cycle and the history append): fold in the replay errors that have come back
  (:meth:`~ado_warp.orchestrator.Orchestrator.update`), then the **counterfactual replay** of
  the models that are due
  (:meth:`~ado_warp.orchestrator.Orchestrator.due`: the active model every cycle, the others at
  ``ado.inactive_rate_hz``). The ``max_windows`` latest windows of ``ado.window_steps`` model steps
  that end by the last record of the stack's :class:`~ado_warp.history.History` are gathered once
  (one launch, shared by every model), and each due model replays them from the recorded start
  states with the recorded commands on the planner's map
  (:class:`ado_warp.replay.WindowScorer`: one ``rollout`` launch for all windows of a model, then
  the discounted errors e). Of these, the windows the model has not been scored on yet (oldest
  first) update its competence; windows that do not fit or read a flagged record are NaN there
  (skipped and counted). A model whose replay raises, or returns non-finite states for a valid
  window, is logged and excluded at the next selection, and its errors are dropped: E and V stay
  as they were. Last, the next cycle's model is selected.

**Where the replays run.** On CPU synchronously inside :meth:`~ReactiveADO.after_cycle`. On CUDA
on a second Warp stream, as captured graphs (one that snapshots the map and gathers the windows,
one per model that replays and scores them and copies e to pinned host memory): the call only
launches the graphs, and a later :meth:`~ReactiveADO.after_cycle` reads the errors once the
graphs' event has completed (queried, never waited for). While one batch is in flight no new one
is launched (its models stay due), so the control cycle never waits for the replays. With
``replay_wait`` (a simulation that models the loop's timing, :func:`ado_warp.sim.run_sim` with a
latency profile) that ``after_cycle`` waits for the batch instead, after the command is out: the
errors then reach the same cycle's selection whatever else loads the GPU, so a run is
reproducible (the timing below, for a robot whose replays finish within a cycle). The main
stream waits (on the device only) for the window gather and the map snapshot before its next
history append and map update. A model whose replay cannot be captured (it raised during the
capture) is replayed with eager launches on the second stream, where it raises again and is
excluded like any failing replay.

**Timing.** A record of cycle c is appended after cycle c + 1's command and replayed right
after; on CPU its error reaches the selection of cycle c + 2 (40 ms later at 50 Hz), on CUDA of
cycle c + 3 (the errors are read back in the next ``after_cycle``), against windows of 4.5 s.

**Timings** (for the effective inference time, the paper's Table II): :attr:`ReactiveADO.own_time`
is the critical-path orchestrator work of the cycle [s] (picking up the selection),
:attr:`ReactiveADO.launch_time` the host work after the command [s] (folding in the errors, due
models, window bookkeeping, launches, the next selection) and
:attr:`ReactiveADO.replay_time` the counterfactual compute [s] (CPU: the replays' wall time; CUDA:
the GPU time of the last batch collected, from timing events).

**C.** With ``ado.latency_profile = "measured"`` call :meth:`ReactiveADO.calibrate` at start-up
(every model's planner cycle timed on this device, the warm start restored afterwards); the
stack's ``observe`` then updates the active model's C every cycle. With a profile C is its figure.

Imports: numpy, warp, the orchestrator, the history, the replay scorer and the kernels layout (the
stack's planner comes in through the stack object).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from ado_warp.history import TIME_TOL, Windows
from ado_warp.kernels.layout import NU, NX
from ado_warp.orchestrator import Orchestrator
from ado_warp.replay import WindowScorer

__all__ = ["CALIBRATION_CYCLES", "ProactiveADO", "ReactiveADO", "ReplayResult"]

_log = logging.getLogger(__name__)

CALIBRATION_CYCLES = 5
"""Planner cycles timed per model at start-up (after one warm-up cycle); the median sets C."""


@dataclass
class ReplayResult:
    """One model's counterfactual replay of one cycle.

    Attributes:
        model: the model replayed.
        errors: discounted error e [m + rad] of the new windows, oldest first, (W,) float64
            (NaN for a window that did not fit or read a flagged record).
        active: whether the model was in control when it was replayed.
        excluded: why the model was excluded ("" when it was not).
    """

    model: str
    errors: np.ndarray
    active: bool
    excluded: str = ""


class _MapSnapshot:
    """A copy of the planner map's published heights and metadata (what the models read)."""

    def __init__(self, terrain):
        self.heights = wp.empty_like(terrain.heights)
        self.meta = wp.empty_like(terrain.meta)

    def copy_from(self, terrain) -> None:
        wp.copy(self.heights, terrain.heights)
        wp.copy(self.meta, terrain.meta)


class ReactiveADO:
    """The reactive orchestrator as the stack's model chooser.

    Args:
        orchestrator: competence and selection over the stack's models (same names, library order).
        stack: the :class:`~ado_warp.stack.ControlStack` it chooses for (its history, map, planner).
        replay_models: models for the counterfactual replay, a mapping or sequence of objects
            with the model interface, one per library name (separate instances from the planner's).
        fixed: None (choose by J) or a model name that is always chosen; the replays of that model
            alone still run (the competence of a fixed-model run, e.g. ``--ado off``).
        max_windows: windows gathered and replayed per launch (default: the records of one
            inactive-model period plus 8, so an inactive model's new windows fit one launch).
        replay_terrain: the map the replays read (an object with ``heights`` and ``meta``, like
            :class:`~ado_warp.terrain.TerrainMap`); default the planner's map (what the robot knows).
        replay_wait: CUDA: the next ``after_cycle`` waits for the replays launched in this one
            (off the control cycle's critical path) instead of taking them only once done: the
            same drive for the same seed under any GPU load (simulation); the robot leaves it off.

    Raises:
        ValueError: the orchestrator's, the stack's and the replay models' names differ.
    """

    def __init__(self, orchestrator: Orchestrator, stack, replay_models: Sequence | Mapping, *,
                 fixed: str | None = None, max_windows: int | None = None, replay_terrain=None,
                 replay_wait: bool = False):
        models = dict(replay_models) if isinstance(replay_models, Mapping) else {m.name: m for m in replay_models}
        names = tuple(stack.model_names)
        if tuple(orchestrator.models) != names:
            raise ValueError(f"orchestrator models {list(orchestrator.models)} differ from the stack's {list(names)}")
        if set(models) != set(names):
            raise ValueError(f"replay_models {sorted(models)} differ from the stack's models {sorted(names)}")
        if fixed is not None and fixed not in names:
            raise ValueError(f"fixed = {fixed!r}: not one of the stack's models {list(names)}")
        self.orch, self.stack, self.models, self.fixed = orchestrator, stack, models, fixed
        self.terrain = stack.terrain if replay_terrain is None else replay_terrain
        cfg = stack.cfg
        self.n_steps, self.dt = int(cfg.ado.window_steps), float(cfg.mppi.dt)
        if max_windows is None:
            max_windows = int(math.ceil(cfg.mppi.rate_hz / cfg.ado.inactive_rate_hz)) + 8
        if isinstance(max_windows, bool) or not isinstance(max_windows, (int, np.integer)) or max_windows < 1:
            raise ValueError(f"max_windows = {max_windows!r}: expected an integer >= 1")
        self.max_windows = int(max_windows)
        h = stack.history
        self.device = h.device
        w, n, dev = self.max_windows, self.n_steps, self.device
        for name, m in models.items():
            if str(m.device) != str(dev):
                raise ValueError(f"replay_models: {name} is on device {m.device} but the stack is on {dev}")
        if str(self.terrain.heights.device) != str(dev):
            raise ValueError(f"replay_terrain is on device {self.terrain.heights.device} but the stack is on {dev}")
        self.scorers = {name: WindowScorer(models[name], w, n, cfg.ado.lam, device=dev) for name in names}
        self._windows = Windows(
            x0=wp.zeros((w, NX), dtype=wp.float32, device=dev),
            controls=wp.zeros((w, n, NU), dtype=wp.float32, device=dev),
            truth=wp.zeros((w, n, NX), dtype=wp.float32, device=dev),
            xi=wp.zeros((w, h.xi_dim), dtype=wp.float32, device=dev),
            t0=wp.zeros(w, dtype=wp.float64, device=dev),
            valid=wp.zeros(w, dtype=wp.int32, device=dev),
            has_xi=wp.zeros(w, dtype=wp.int32, device=dev),
        )
        self._last_t0 = {name: -math.inf for name in names}
        self.own_time = 0.0
        self.launch_time = 0.0
        self.replay_time = 0.0
        self.results: list[ReplayResult] = []
        self.reason = ""
        self.active_errors: list[float] = []
        self.ahead: list[tuple[float, str, float]] = []  # (window start [s], model, e): see _score
        self.replay_failures = 0
        self.launches = 0
        self.deferred = 0
        self.replays = {name: 0 for name in names}
        self._exclude_next: list[ReplayResult] = []
        self._async = dev.is_cuda
        self.replay_wait = bool(replay_wait)
        self._inflight: list[tuple[str, int, bool, str, tuple]] = []
        m = len(names)
        self._no_scores = np.full(m, math.nan)
        self._at_select = (self._no_scores, np.full((m, orchestrator.clusters), math.nan),
                           np.full((m, orchestrator.clusters), math.nan), self._no_scores, None)
        self._p_seen = None
        self._next: tuple | None = None  # the next cycle's (model, reason, what the selection saw)
        self._current: str | None = None  # the model chosen for this cycle
        if self._async:
            self.stream = wp.Stream(dev)
            self._snapshot = _MapSnapshot(self.terrain)
            self._inputs_done = wp.Event(dev)
            self._start = wp.Event(dev, enable_timing=True)
            self._done = wp.Event(dev, enable_timing=True)
            self._valid_h = wp.zeros(w, dtype=wp.int32, device="cpu", pinned=True)
            self._xi_h = wp.zeros((w, h.xi_dim), dtype=wp.float32, device="cpu", pinned=True)
            self._e_h = {name: wp.zeros(w, dtype=wp.float64, device="cpu", pinned=True) for name in names}
            self._valid_np = self._valid_h.numpy()  # views of the pinned memory the graphs write
            self._xi_np = self._xi_h.numpy()
            self._e_np = {name: a.numpy() for name, a in self._e_h.items()}
            self._graphs: dict[str, object] = {}
            self._capture()

    # ------------------------------------------------------------------------------------------
    def _gather(self) -> None:
        """Snapshot the map (CUDA) and gather the latest windows (ending at the last record when the launch runs)."""
        if self._async:
            self._snapshot.copy_from(self.terrain)
        self.stack.history.windows(self.n_steps, self.dt, self.max_windows, out=self._windows, check=False)

    def _replay(self, name: str, rows: int):
        win = self._windows
        a = self.max_windows - rows
        terrain = self._snapshot if self._async else self.terrain
        return self.scorers[name].run(win.x0[a:], win.controls[a:], terrain, win.truth[a:])

    def _capture(self) -> None:
        """Capture the gather graph and one replay graph per model on the second stream (CUDA).

        Each part runs once outside the capture first (module loads), on whatever the history
        holds. A model whose replay raises there gets no graph (replayed eagerly, see the module
        docstring).
        """
        with wp.ScopedStream(self.stream):
            self._gather()
            wp.capture_begin(stream=self.stream)
            try:
                self._gather()
                wp.copy(self._valid_h, self._windows.valid)
                wp.copy(self._xi_h, self._windows.xi)
            finally:
                self._graphs[""] = wp.capture_end(stream=self.stream)
            for name in self.models:
                try:
                    self._replay(name, self.max_windows)
                except Exception as ex:
                    _log.warning("ado: %s: its replay raised %s at start-up (%s); replayed without a graph",
                                 name, type(ex).__name__, ex)
                    self._graphs[name] = None
                    continue
                wp.synchronize_stream(self.stream)
                wp.capture_begin(stream=self.stream)
                try:
                    _, e = self._replay(name, self.max_windows)
                    wp.copy(self._e_h[name], e)
                finally:
                    self._graphs[name] = wp.capture_end(stream=self.stream)
            wp.synchronize_stream(self.stream)

    # ------------------------------------------------------------------------------------------
    def calibrate(self, state, cycles: int = CALIBRATION_CYCLES) -> dict[str, float]:
        """Time every model's planner cycle from ``state`` (NX,) at start-up and record it in C.

        The planner's warm start, noise counter and temperature are restored afterwards, so the
        run starts as without calibration. Returns the median cycle time per model [ms].
        """
        planner = self.stack.planner
        saved = [(a, a.numpy().copy()) for a in (planner.nominal, planner.seed, planner.temperature)]
        active = planner.active
        out = {}
        try:
            for name in self.stack.model_names:
                planner.set_model(name)
                planner.step(state)  # warm-up (first launch on CPU compiles)
                times = []
                for _ in range(int(cycles)):
                    times.append(planner.step(state).latency * 1e3)
                    planner.read_extra()  # the cycle's post-cycle work done, as between cycles at run time
                out[name] = float(np.median(times))
                self.orch.record_latency(name, out[name])
        finally:
            for a, v in saved:
                a.assign(v)
            planner.set_model(active)
        return out

    def observe(self, model: str, latency: float) -> None:
        """The planner time [s] of the cycle that ``model`` just ran (the measured C while active)."""
        if self.fixed is None or model == self.fixed:
            self.orch.record_latency(model, latency * 1e3)

    def exclude(self, model: str, why: str) -> None:
        """Exclude a model for the rest of this cycle (the stack's fallback told us it failed)."""
        self.orch.exclude(model, why)

    # ------------------------------------------------------------------------------------------
    def _new_rows(self, name: str, t0: np.ndarray) -> int:
        """How many of the latest windows (start times ``t0``, oldest first) ``name`` has not been scored on."""
        new = int((t0 > self._last_t0[name] + TIME_TOL).sum())
        if new:
            self._last_t0[name] = float(t0[-1])
        return new

    def _latest_starts(self) -> tuple[np.ndarray, np.ndarray]:
        """Start times [s] of the windows the next gather returns and the index of the model that
        ran each start's cycle (host mirror of the history), oldest first."""
        h = self.stack.history
        times = h.times()
        last = int(np.searchsorted(times, times[-1] - self.n_steps * self.dt + TIME_TOL, side="right")) - 1
        idx = last - np.arange(self.max_windows)[::-1]
        idx = idx[idx >= 0]
        return times[idx], h.models()[idx]

    def _window_weights(self, xi_h: np.ndarray, rows: int):
        """Responsibilities of the newest ``rows`` windows for :meth:`Orchestrator.update` (None: reactive)."""
        return None

    def _p_future(self):
        """P(k | xi_future) for :meth:`Orchestrator.select` (None: reactive)."""
        return None

    def _score(self, name: str, rows: int, e_h: np.ndarray, valid_h: np.ndarray, active: bool,
               xi_h: np.ndarray | None = None, starts: tuple | None = None) -> ReplayResult:
        """Check a replay's errors (the newest ``rows`` windows) and fold them into the competence;
        ``starts`` = (start times, index of the model that ran each start's cycle) of the windows
        (:meth:`_latest_starts`), whose last ``rows`` are these: a window started under ``name``
        goes to :attr:`ahead`.

        A valid window with a non-finite error means the model returned non-finite states: the
        result names why and nothing is folded in (the model is excluded at the next selection)."""
        e_h, valid_h = e_h[-rows:].copy(), valid_h[-rows:]
        bad = (valid_h == 1) & ~np.isfinite(e_h)
        if bad.any():
            return self._failed(name, e_h, active,
                                f"replay returned non-finite states in {int(bad.sum())} of {int((valid_h == 1).sum())} valid windows")
        e_h[valid_h != 1] = math.nan
        self.orch.update(name, e_h, weights=None if xi_h is None else self._window_weights(xi_h, rows))
        if active:
            self.active_errors.extend(float(x) for x in e_h if math.isfinite(x))
        if starts is not None:
            t0s, ran = starts
            mine = self.stack.model_index(name)
            for x, t0, who in zip(e_h[::-1], t0s[::-1][:rows], ran[::-1]):  # newest first: they align at the end
                if who == mine and math.isfinite(x):
                    self.ahead.append((float(t0), name, float(x)))
        return ReplayResult(name, e_h, active)

    def _failed(self, name: str, errors: np.ndarray, active: bool, why: str) -> ReplayResult:
        self.replay_failures += 1
        _log.warning("ado: %s: %s; excluded at the next selection, competence unchanged", name, why)
        return ReplayResult(name, errors, active, why)

    def _collect(self) -> list[ReplayResult]:
        """The results of the batch launched earlier once its event has completed (CUDA; waits for
        it only with ``replay_wait``)."""
        if not self._inflight:
            return []
        if self.replay_wait:
            wp.synchronize_event(self._done)
        elif not self._done.is_complete:
            return []
        out = []
        for name, rows, active, error, starts in self._inflight:
            if error:
                out.append(self._failed(name, np.full(rows, math.nan), active, error))
            else:
                out.append(self._score(name, rows, self._e_np[name], self._valid_np, active, self._xi_np, starts))
        self.replay_time = wp.get_event_elapsed_time(self._start, self._done, synchronize=False) * 1e-3
        self._inflight = []
        return out

    # ------------------------------------------------------------------------------------------
    def _select(self) -> tuple[str, str, tuple]:
        """One selection: the exclusions from failed replays, J, the rules; with what it saw."""
        o = self.orch
        o.begin_cycle()
        for r in self._exclude_next:
            o.exclude(r.model, r.excluded)
        self._exclude_next = []
        if self.fixed is not None:
            name, reason = self.fixed, "fixed model"
            o.active = name
            J = self._no_scores
        else:
            name, reason = o.select(self._p_future())
            J = o.last_scores
        return name, reason, (J, o.E.copy(), o.V.copy(), o.C.copy(), self._p_seen)

    def choose(self, t: float, state) -> str:
        """The model of this cycle: selected at the end of the last :meth:`after_cycle`, from the
        competence, latencies and terrain ahead known then (nothing changes them between the two
        calls), so the cycle's critical path only picks it up; the first cycle selects here."""
        t0 = time.perf_counter()
        if self._next is None:
            self._next = self._select()
        name, self.reason, self._at_select = self._next
        self._next = None
        self._current = name
        self.own_time = time.perf_counter() - t0
        return name

    def after_cycle(self, t: float) -> None:
        """Fold in the replays that have come back, replay the due models on the history, and
        select the next cycle's model (call once the cycle's command is out; see the module docstring)."""
        t0 = time.perf_counter()
        sync = self._replays_after_cycle(t)
        self._next = self._select()
        self.launch_time = time.perf_counter() - t0 - sync

    def _replays_after_cycle(self, t: float) -> float:
        """Collect, then replay the due models; returns the wall time of replays run or waited for
        here (CPU; CUDA with ``replay_wait``) [s]."""
        w0 = time.perf_counter()
        self.results = self._collect() if self._async else []
        waited = time.perf_counter() - w0 if self.replay_wait else 0.0
        self._exclude_next.extend(r for r in self.results if r.excluded)
        h = self.stack.history
        if h.size < 2 or h.last_time - h.first_time < self.n_steps * self.dt - TIME_TOL:
            return waited  # no window fits the history yet: nothing to replay, and no model booked as evaluated
        if self._async and self._inflight:
            self.deferred += 1  # the last batch is still running: its models stay due
            return waited
        active = self.orch.active if self.fixed is None else self.fixed
        if self.fixed is not None:
            due = [self.fixed]
        elif active is None:
            due = list(self.orch.models)  # no model in control yet: every model is due
            self.orch.due(t)
        else:
            due = self.orch.due(t, active=active)
        starts = self._latest_starts()
        jobs = [(name, self._new_rows(name, starts[0])) for name in due]
        jobs = [(name, rows) for name, rows in jobs if rows > 0]
        if not jobs:
            return waited
        self.launches += 1
        for name, _ in jobs:
            self.replays[name] += 1
        if self._async:
            self._launch(jobs, active, starts)
            return waited
        r0 = time.perf_counter()
        self.results = self._run_sync(jobs, active, starts)
        self._exclude_next.extend(r for r in self.results if r.excluded)
        self.replay_time = time.perf_counter() - r0
        return self.replay_time

    def _run_sync(self, jobs, active, starts) -> list[ReplayResult]:
        self._gather()
        valid_h, xi_h = self._windows.valid.numpy(), self._windows.xi.numpy()
        out = []
        for name, rows in jobs:
            try:
                _, e = self._replay(name, rows)
                e_h = e.numpy()
            except Exception as ex:  # a model that raises must not stop the control cycle
                out.append(self._failed(name, np.full(rows, math.nan), name == active,
                                        f"replay raised {type(ex).__name__}: {ex}"))
                continue
            out.append(self._score(name, rows, e_h, valid_h, name == active, xi_h, starts))
        return out

    def _launch(self, jobs, active, starts) -> None:
        """Launch the gather graph and the due models' replay graphs on the second stream (CUDA)."""
        main = wp.get_stream(self.device)
        self.stream.wait_stream(main)  # this cycle's history append and map update
        self.stream.record_event(self._start)
        wp.capture_launch(self._graphs[""], stream=self.stream)
        self.stream.record_event(self._inputs_done)
        main.wait_event(self._inputs_done)  # the next append and map update wait on the device only
        for name, rows in jobs:
            error = ""
            try:
                if self._graphs[name] is not None:
                    wp.capture_launch(self._graphs[name], stream=self.stream)
                else:
                    with wp.ScopedStream(self.stream):
                        _, e = self._replay(name, self.max_windows)
                        wp.copy(self._e_h[name], e)
            except Exception as ex:
                error = f"replay raised {type(ex).__name__}: {ex}"
            self._inflight.append((name, rows, name == active, error, starts))
        self.stream.record_event(self._done)

    def snapshot(self) -> dict:
        """J, E, V, C of every model as the last :meth:`choose` saw them (JSON-ready), the choice,
        its reason, the windows replayed since and the models excluded. E and V are the
        competence over all terrain (the last cluster column: the only one when reactive); a
        proactive chooser adds ``E_k``, ``V_k`` per model and cluster and ``p_future``."""
        names = list(self.orch.models)
        J, E, V, C, p = self._at_select

        def f(x):
            x = float(x)
            return x if math.isfinite(x) else None

        out = {
            "active": self._current,
            "reason": self.reason,
            "J": {n: f(J[i]) for i, n in enumerate(names)},
            "E": {n: f(E[i, -1]) for i, n in enumerate(names)},
            "V": {n: f(V[i, -1]) for i, n in enumerate(names)},
            "C": {n: f(C[i]) for i, n in enumerate(names)},
            "replayed": {r.model: len(r.errors) for r in self.results},
            "excluded": self.orch.excluded,
        }
        if self.orch.clusters > 1:
            out["E_k"] = {n: [f(v) for v in E[i, :-1]] for i, n in enumerate(names)}
            out["V_k"] = {n: [f(v) for v in V[i, :-1]] for i, n in enumerate(names)}
            out["p_future"] = None if p is None else [f(v) for v in p]
        return out


class ProactiveADO(ReactiveADO):
    """Proactive ADO (paper Sec. IV-B, Eq. 3): the reactive orchestrator with a terrain-conditioned
    competence map and a score weighted by the terrain ahead.

    The stack must have a semantic map (``ControlStack(semantics=...)``: its history records the
    context P(k | xi) of each cycle's cell, its :attr:`~ado_warp.stack.ControlStack.context` the
    clusters along each nominal). The orchestrator has K + 1 clusters: K terrain clusters and a
    last column over all terrain, the reactive competence.

    * **Update** (extended Eqs. 1-2): a window whose start record has a context updates cluster k
      with weight P(k | xi at its start) and the all-terrain column with weight 1; a window
      without one (ground the camera had not seen) updates the all-terrain column only.
    * **Selection** (Eq. 3): J_i = sum_k p_k [alpha E_ik + beta V_ik + gamma C_i] with p the
      previous cycle's P(k | xi_future) along its nominal (steps weighted by lambda^j), whose
      unknown share goes to the all-terrain column: on unseen ground the score is the reactive one.

    Args:
        orchestrator: with ``clusters`` = K + 1.
        stack: a :class:`~ado_warp.stack.ControlStack` with a semantic map.
        replay_models, fixed, max_windows, replay_terrain: as :class:`ReactiveADO`.

    Raises:
        ValueError: a stack without a semantic map, or an orchestrator of another cluster count.
    """

    def __init__(self, orchestrator: Orchestrator, stack, replay_models: Sequence | Mapping, **kwargs):
        if getattr(stack, "context", None) is None:
            raise ValueError("proactive ADO needs a stack with a semantic map (ControlStack(semantics=...))")
        k = stack.context.clusters
        if orchestrator.clusters != k + 1:
            raise ValueError(f"orchestrator has {orchestrator.clusters} clusters; proactive ADO with {k} terrain "
                             f"clusters needs {k + 1} (the last: all terrain)")
        super().__init__(orchestrator, stack, replay_models, **kwargs)

    def _window_weights(self, xi_h: np.ndarray, rows: int) -> np.ndarray:
        p = np.asarray(xi_h[-rows:], np.float64)
        known = np.isfinite(p).all(axis=1)
        w = np.zeros((rows, p.shape[1] + 1))
        w[known, :-1] = np.clip(p[known], 0.0, 1.0)
        w[:, -1] = 1.0
        return w

    def _p_future(self):
        p = np.asarray(self.stack.context.p_future, np.float64).copy()
        if not np.isfinite(p).all() or (p < 0.0).any() or p.sum() <= 0.0:
            p = np.zeros(len(p))
            p[-1] = 1.0  # no usable context (e.g. before the first cycle): the reactive score
        self._p_seen = p
        return p

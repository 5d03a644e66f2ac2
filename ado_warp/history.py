"""Device ring buffer of the executed control cycles, and counterfactual windows at the model step.

Every control cycle (50 Hz) the stack appends one record: the time ``t`` [s], the state estimate
(ground-truth pose and velocities, like the paper's motion capture, in the layout of
:mod:`ado_warp.state`), the command actually applied, the active model, the measured latency [ms]
and, when part 2 provides it, the visual context ``xi`` (the feature vector or the cluster
responsibilities P(k|xi), ``xi_dim`` values).

**What a record means.** Record c holds the state at ``t_c`` and the command that was in effect
from ``t_c`` until ``t_{c+1}`` (zero-order hold between cycles; the caller records what the
actuator got, so with a stale command the older one). Times must increase strictly.

**Windows at the model step** (:meth:`History.windows`), the definition the counterfactual replay
uses (the models take one command per model step ``dt``, 0.15 s = 7.5 cycles at 50 Hz):

* a window starts at a record ``s`` (time ``T_0 = t_s``) and has boundaries
  ``T_j = T_0 + j dt``, j = 0..N;
* ``x0`` is the recorded state at ``T_0``;
* ``controls[j]`` (j = 0..N-1) is the time average of the zero-order-held command over
  ``[T_j, T_{j+1})``: sum over records c of ``u_c * |[t_c, t_{c+1}) intersect [T_j, T_{j+1})|``,
  divided by ``dt``. A record that covers an interval only in part (a command change inside it)
  contributes the covered fraction; this keeps the integral of the command (e.g. distance at the
  commanded speed) over each step;
* ``truth[j]`` (j = 0..N-1) is the state at ``T_{j+1}``, linearly interpolated between the two
  records around it (angles roll, pitch, yaw along the shorter arc, the result wrapped to
  [-pi, pi)); a record exactly at ``T_{j+1}`` is taken as is;
* a window is complete only if ``t_first <= T_0`` and ``T_N <= t_last`` (times within
  :data:`TIME_TOL` count as equal): every interval is then fully covered by records. The latest
  window is the one with the latest start record whose ``T_N`` is at or before ``end``; earlier
  windows start ``stride`` records earlier each; they are returned oldest first.

A window is **invalid** (``valid = 0``, every value of it NaN) when it does not fit into the
recorded span (not enough history, or its records were overwritten by the ring), or when a part
it reads was flagged non-finite at :meth:`History.append`: the state of the start record or of a
record around a boundary, the command of a record it averages. Non-finite records are stored
with their flag and counted, never used silently; invalid windows give NaN errors, which the
orchestrator skips and counts.

The gathering is one Warp kernel launch over the windows (a binary search over the ring's times
per boundary), no host loop over the buffer.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ado_warp.kernels.layout import NU, NX, PITCH, ROLL, YAW

wp.set_module_options({"enable_backward": False})

__all__ = [
    "FLAG_COMMAND",
    "FLAG_LATENCY",
    "FLAG_NO_XI",
    "FLAG_STATE",
    "FLAG_XI",
    "TIME_TOL",
    "History",
    "Windows",
]

_log = logging.getLogger(__name__)

FLAG_STATE = 1
"""Record flag: the state estimate has a non-finite entry."""
FLAG_COMMAND = 2
"""Record flag: the command has a non-finite entry."""
FLAG_LATENCY = 4
"""Record flag: the latency is non-finite or negative."""
FLAG_XI = 8
"""Record flag: the visual context has a non-finite entry."""
FLAG_NO_XI = 16
"""Record flag: no visual context was recorded."""
TIME_TOL = 1e-9
"""Times closer than this [s] count as equal (float64 round-off of ``T_0 + j dt``)."""

_C_TOL = wp.constant(wp.float64(TIME_TOL))
_C_STATE = wp.constant(FLAG_STATE)
_C_COMMAND = wp.constant(FLAG_COMMAND)
_C_NO_XI = wp.constant(FLAG_XI | FLAG_NO_XI)


@wp.func
def _phys(i: int, start: int, cap: int) -> int:
    """Ring slot of logical record i (0 = oldest held)."""
    return (start + i) % cap


@wp.func
def _last_at_or_before(t: wp.array(dtype=wp.float64), start: int, size: int, cap: int, time: wp.float64) -> int:
    """Largest logical index i with ``t[i] <= time + TIME_TOL``, or -1 if none."""
    lo = int(0)
    hi = size - 1
    ans = int(-1)
    while lo <= hi:
        mid = (lo + hi) // 2
        if t[_phys(mid, start, cap)] <= time + _C_TOL:
            ans = mid
            lo = mid + 1
        else:
            hi = mid - 1
    return ans


@wp.func
def _wrap(a: float) -> float:
    """Angle [rad] wrapped to [-pi, pi)."""
    return a - 2.0 * wp.pi * wp.floor((a + wp.pi) / (2.0 * wp.pi))


# staging row layout (float64): t, model index, flags, sequence number, state (NX), command (NU),
# latency, xi (xi_dim)
_S_SEQ = 3
_S_STATE = 4
_S_COMMAND = _S_STATE + NX
_S_LATENCY = _S_COMMAND + NU
_S_XI = _S_LATENCY + 1


@wp.kernel
def _append_kernel(
    # Params:
    xi_dim: int,
    # In:
    stage: wp.array(dtype=wp.float64),
    # Out:
    ring_out: wp.array(dtype=wp.int32),
    t_out: wp.array(dtype=wp.float64),
    state_out: wp.array2d(dtype=wp.float32),
    command_out: wp.array2d(dtype=wp.float32),
    model_out: wp.array(dtype=wp.int32),
    latency_out: wp.array(dtype=wp.float32),
    flag_out: wp.array(dtype=wp.int32),
    xi_out: wp.array2d(dtype=wp.float32),
):
    """Write the staged record into the ring slot at the head (``ring_out[0]``) and advance the
    head and the size (``ring_out[1]``): the slot is read on the device, so the launch can be captured.

    A record is written once: only if its sequence number is above the last one written
    (``ring_out[2]``), so a captured launch that runs again before a new record is staged does nothing.
    """
    cap = t_out.shape[0]
    seq = int(stage[_S_SEQ])
    if seq <= ring_out[2]:
        return
    ring_out[2] = seq
    slot = ring_out[0]
    t_out[slot] = stage[0]
    model_out[slot] = wp.int32(stage[1])
    flag_out[slot] = wp.int32(stage[2])
    for i in range(NX):
        state_out[slot, i] = wp.float32(stage[_S_STATE + i])
    for i in range(NU):
        command_out[slot, i] = wp.float32(stage[_S_COMMAND + i])
    latency_out[slot] = wp.float32(stage[_S_LATENCY])
    for i in range(xi_dim):
        xi_out[slot, i] = wp.float32(stage[_S_XI + i])
    ring_out[0] = (slot + 1) % cap
    ring_out[1] = wp.min(ring_out[1] + 1, cap)


@wp.kernel
def _windows_kernel(
    # Params:
    n_steps: int,
    dt: wp.float64,
    stride: int,
    t_end: wp.float64,
    # In:
    ring: wp.array(dtype=wp.int32),
    t: wp.array(dtype=wp.float64),
    state: wp.array2d(dtype=wp.float32),
    command: wp.array2d(dtype=wp.float32),
    flag: wp.array(dtype=wp.int32),
    xi: wp.array2d(dtype=wp.float32),
    # Out:
    x0_out: wp.array2d(dtype=wp.float32),
    controls_out: wp.array3d(dtype=wp.float32),
    truth_out: wp.array3d(dtype=wp.float32),
    xi_out: wp.array2d(dtype=wp.float32),
    t0_out: wp.array(dtype=wp.float64),
    valid_out: wp.array(dtype=wp.int32),
    has_xi_out: wp.array(dtype=wp.int32),
):
    """One thread per window w (0 = oldest): gather x0, time-averaged commands and boundary states.

    The ring's head and size come from ``ring`` (written by the append kernel), so a captured
    launch reads the history as it is when the graph runs; ``t_end`` NaN means the last record's time.
    """
    w = wp.tid()
    count = x0_out.shape[0]
    nan = wp.float32(wp.nan)
    cap = t.shape[0]
    size = ring[1]
    start = (ring[0] - size + cap) % cap
    end = t_end
    if wp.isnan(end):
        end = t[(ring[0] - 1 + cap) % cap]
    span = dt * wp.float64(n_steps)
    last = int(-1)
    if size > 0:
        last = _last_at_or_before(t, start, size, cap, end - span)
    s = last - (count - 1 - w) * stride
    ok = int(1)
    if last < 0 or s < 0:
        ok = 0
    if ok == 1:
        ps = _phys(s, start, cap)
        t0 = t[ps]
        if (flag[ps] & _C_STATE) != 0:
            ok = 0
        for i in range(NX):
            x0_out[w, i] = state[ps, i]
        for j in range(n_steps):
            a = t0 + dt * wp.float64(j)
            b = t0 + dt * wp.float64(j + 1)
            # commands: time average over [a, b) of the zero-order-held record commands
            k = int(_last_at_or_before(t, start, size, cap, a))
            acc0 = wp.float64(0.0)
            acc1 = wp.float64(0.0)
            covered = wp.float64(0.0)
            while k < size and k >= 0:
                pk = _phys(k, start, cap)
                tk = t[pk]
                if tk >= b - _C_TOL:
                    break
                t_next = tk
                if k + 1 < size:
                    t_next = t[_phys(k + 1, start, cap)]
                lo = wp.max(tk, a)
                hi = wp.min(t_next, b)
                if hi > lo:
                    if (flag[pk] & _C_COMMAND) != 0:
                        ok = 0
                    acc0 += wp.float64(command[pk, 0]) * (hi - lo)
                    acc1 += wp.float64(command[pk, 1]) * (hi - lo)
                    covered += hi - lo
                k += 1
            if covered > wp.float64(0.0):
                controls_out[w, j, 0] = wp.float32(acc0 / covered)
                controls_out[w, j, 1] = wp.float32(acc1 / covered)
            else:
                ok = 0
            # state at b: linear interpolation between the records around it
            i0 = _last_at_or_before(t, start, size, cap, b)
            p0 = _phys(i0, start, cap)
            if (flag[p0] & _C_STATE) != 0:
                ok = 0
            frac = wp.float64(0.0)
            p1 = p0
            if i0 + 1 < size and wp.abs(t[p0] - b) > _C_TOL:
                p1 = _phys(i0 + 1, start, cap)
                frac = (b - t[p0]) / (t[p1] - t[p0])
                if (flag[p1] & _C_STATE) != 0:
                    ok = 0
            f = wp.float32(frac)
            for i in range(NX):
                v0 = state[p0, i]
                d = state[p1, i] - v0
                if i == ROLL or i == PITCH or i == YAW:
                    truth_out[w, j, i] = _wrap(v0 + f * _wrap(d))
                else:
                    truth_out[w, j, i] = v0 + f * d
        t0_out[w] = t0
        has = int(1)
        if (flag[ps] & _C_NO_XI) != 0:
            has = 0
        has_xi_out[w] = has
        for i in range(xi_out.shape[1]):
            if has == 1:
                xi_out[w, i] = xi[ps, i]
            else:
                xi_out[w, i] = nan
    if ok == 0:
        for i in range(NX):
            x0_out[w, i] = nan
        for j in range(n_steps):
            for i in range(NU):
                controls_out[w, j, i] = nan
            for i in range(NX):
                truth_out[w, j, i] = nan
        for i in range(xi_out.shape[1]):
            xi_out[w, i] = nan
        has_xi_out[w] = 0
        t0_out[w] = wp.float64(wp.nan)
    valid_out[w] = wp.int32(ok)


@dataclass
class Windows:
    """Counterfactual windows gathered from the history, all Warp arrays on the history's device.

    Attributes:
        x0: start states, shape (W, NX), float32.
        controls: commands per model step (time averages, see the module docstring), (W, N, NU), float32.
        truth: states at the step boundaries T_1..T_N, (W, N, NX), float32.
        xi: visual context recorded at each window start, (W, xi_dim), float32 (NaN where none).
        t0: start time T_0 [s] of each window, (W,), float64 (NaN for an invalid window).
        valid: 1 for a complete window of clean records, else 0 (its values are NaN), (W,), int32.
        has_xi: 1 where a finite context was recorded at the window start, (W,), int32.
    """

    x0: wp.array
    controls: wp.array
    truth: wp.array
    xi: wp.array
    t0: wp.array
    valid: wp.array
    has_xi: wp.array

    def __len__(self) -> int:
        return self.x0.shape[0]


class History:
    """Ring buffer of the last ``capacity`` control cycles as Warp arrays on one device.

    Attributes (Warp arrays, indexed by ring slot; :meth:`order` gives the slots oldest first):
        t: record times [s], (capacity,), float64.
        state: state estimates (layout of :mod:`ado_warp.state`), (capacity, NX), float32.
        command: applied commands (speed [m/s], steer [rad]), (capacity, NU), float32.
        model: index of the active model in the library, (capacity,), int32.
        latency: measured cycle latency [ms], (capacity,), float32.
        xi: visual context, (capacity, xi_dim), float32 (NaN where none).
        flag: OR of the ``FLAG_*`` bits of each record, (capacity,), int32.

    Args:
        capacity: records held (e.g. 50 Hz x 10 s = 500); older ones are overwritten.
        xi_dim: entries of the visual context per record (>= 1: 3 DINO-PCA channels, or K responsibilities).
        device: Warp device ("cpu", "cuda:0"); None = Warp's default.
    """

    def __init__(self, capacity: int, *, xi_dim: int = 3, device=None):
        if not isinstance(capacity, (int, np.integer)) or isinstance(capacity, bool) or capacity < 2:
            raise ValueError(f"capacity = {capacity!r}: need an integer >= 2 (records)")
        if not isinstance(xi_dim, (int, np.integer)) or isinstance(xi_dim, bool) or xi_dim < 1:
            raise ValueError(f"xi_dim = {xi_dim!r}: need an integer >= 1")
        self.capacity, self.xi_dim = int(capacity), int(xi_dim)
        self.device = wp.get_device(device)
        cap, dev = self.capacity, self.device
        self.t = wp.zeros(cap, dtype=wp.float64, device=dev)
        self.state = wp.zeros((cap, NX), dtype=wp.float32, device=dev)
        self.command = wp.zeros((cap, NU), dtype=wp.float32, device=dev)
        self.model = wp.zeros(cap, dtype=wp.int32, device=dev)
        self.latency = wp.zeros(cap, dtype=wp.float32, device=dev)
        self.xi = wp.zeros((cap, self.xi_dim), dtype=wp.float32, device=dev)
        self.flag = wp.zeros(cap, dtype=wp.int32, device=dev)
        self._ring = wp.zeros(3, dtype=wp.int32, device=dev)  # head, size, last sequence written (device side)
        # one staging row, written on the host; on CUDA in pinned memory, and the copy to the device
        # plus the append kernel are one captured graph (no host synchronisation per append; before
        # the row is rewritten, the last copy out of it must have run: an event says so)
        n_stage = _S_XI + self.xi_dim
        self._stage_cpu = wp.zeros(n_stage, dtype=wp.float64, device="cpu", pinned=dev.is_cuda)
        self._stage_host = self._stage_cpu.numpy()  # shares the array's memory
        self._graph = None
        if dev.is_cpu:
            self._stage = self._stage_cpu
        else:
            self._stage = wp.zeros(n_stage, dtype=wp.float64, device=dev)
            self._copied = wp.Event(dev)
            with wp.ScopedCapture(device=dev) as cap_:
                self.launch_append()
            self._graph = cap_.graph
        self._times = np.zeros(cap, dtype=np.float64)  # host mirror of t (one float per append)
        self._models = np.zeros(cap, dtype=np.int32)  # host mirror of the model index
        self._head = 0  # next slot to write
        self.size = 0
        self.appended = 0
        self.flagged = 0

    # ------------------------------------------------------------------------------------------
    def clear(self) -> None:
        """Forget every record (e.g. at an episode reset, where the state jumps)."""
        self._head, self.size = 0, 0
        self._ring.assign(np.array([0, 0, self.appended], np.int32))  # records staged before stay written

    @property
    def start(self) -> int:
        """Ring slot of the oldest record held."""
        return (self._head - self.size) % self.capacity

    def order(self) -> np.ndarray:
        """Ring slots of the records held, oldest first, shape (size,), int64."""
        return (self.start + np.arange(self.size)) % self.capacity

    @property
    def first_time(self) -> float:
        """Time [s] of the oldest record held (NaN when empty)."""
        return float(self._times[self.start]) if self.size else math.nan

    @property
    def last_time(self) -> float:
        """Time [s] of the latest record (NaN when empty)."""
        return float(self._times[(self._head - 1) % self.capacity]) if self.size else math.nan

    def times(self) -> np.ndarray:
        """Times [s] of the records held, oldest first (host copy), shape (size,), float64."""
        return self._times[self.order()].copy()

    def models(self) -> np.ndarray:
        """Model index of the records held, oldest first (host copy, as :meth:`times`), (size,), int32."""
        return self._models[self.order()].copy()

    def append(self, t: float, state, command, model_index: int, latency: float, xi=None) -> int:
        """Append one executed cycle now: :meth:`stage` it and :meth:`launch_append`; returns its flags.

        On CUDA the device copy is asynchronous (pinned staging row, one captured graph); the
        next append waits, if it must, until that copy has left the staging row.
        """
        if self._graph is not None and self.appended and not self._copied.is_complete:
            wp.synchronize_event(self._copied)  # the last append's copy out of the staging row
        flags = self.stage(t, state, command, model_index, latency, xi)
        if self._graph is not None:
            stream = wp.get_stream(self.device)
            wp.capture_launch(self._graph, stream=stream)
            stream.record_event(self._copied)
        else:
            self.launch_append()
        return flags

    def stage(self, t: float, state, command, model_index: int, latency: float, xi=None) -> int:
        """Check one executed cycle and write it into the staging row; returns its flags (0 = clean).

        The record reaches the device ring at the next :meth:`launch_append` (its own, or one
        captured into another graph: the control stack's planner cycle runs it), which must come
        before the staging row is written again; the host side (:meth:`times`, :attr:`size`)
        counts it at once. :meth:`append` does both.

        Args:
            t: cycle time [s]; finite and later than the previous record's.
            state: state estimate at ``t``, (NX,) in the layout of :mod:`ado_warp.state`.
            command: command in effect from ``t`` until the next record, (NU,) (speed [m/s], steer [rad]).
            model_index: index of the active model in the library (>= 0).
            latency: measured latency of the cycle [ms].
            xi: visual context, (xi_dim,), or None when part 2 gives none this cycle.

        Non-finite state, command, latency or xi entries are stored, flagged (``FLAG_*``) and
        counted in :attr:`flagged`; windows that read a flagged state or command are invalid.

        Raises:
            ValueError: a non-finite or non-increasing time, a wrong shape, or a bad model index.
        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t = {t!r}: the record time must be finite")
        if self.size and t <= self._times[(self._head - 1) % self.capacity]:
            prev = self._times[(self._head - 1) % self.capacity]
            raise ValueError(f"t = {t!r} s is not after the previous record's t = {prev!r} s")
        state = np.asarray(state, dtype=np.float64)
        command = np.asarray(command, dtype=np.float64)
        if state.ndim != 1:
            state = state.reshape(-1)
        if command.ndim != 1:
            command = command.reshape(-1)
        if state.shape != (NX,):
            raise ValueError(f"state has shape {state.shape}, expected ({NX},)")
        if command.shape != (NU,):
            raise ValueError(f"command has shape {command.shape}, expected ({NU},)")
        if isinstance(model_index, bool) or not isinstance(model_index, (int, np.integer)) or model_index < 0:
            raise ValueError(f"model_index = {model_index!r}: expected an integer >= 0")
        latency = float(latency)
        if xi is not None:
            xi = np.asarray(xi, dtype=np.float64).reshape(-1)
            if xi.shape != (self.xi_dim,):
                raise ValueError(f"xi has shape {xi.shape}, expected ({self.xi_dim},)")
        slot = self._head
        stage = self._stage_host  # written only once every check has passed
        stage[_S_STATE : _S_STATE + NX] = state
        stage[_S_COMMAND : _S_COMMAND + NU] = command
        stage[_S_LATENCY] = latency
        stage[_S_XI:] = np.nan if xi is None else xi
        flags = 0 if xi is not None else FLAG_NO_XI
        # one finiteness test of the whole row; the flags are worked out only for a bad one
        if not np.isfinite(stage[_S_STATE : _S_XI if xi is None else None]).all() or latency < 0.0:
            if not np.isfinite(state).all():
                flags |= FLAG_STATE
            if not np.isfinite(command).all():
                flags |= FLAG_COMMAND
            if not math.isfinite(latency) or latency < 0.0:
                flags |= FLAG_LATENCY
            if xi is not None and not np.isfinite(xi).all():
                flags |= FLAG_XI
        stage[0], stage[1], stage[2], stage[_S_SEQ] = t, model_index, flags, self.appended + 1
        if flags & (FLAG_STATE | FLAG_COMMAND | FLAG_LATENCY | FLAG_XI):
            self.flagged += 1
            if self.flagged == 1 or self.flagged % 1000 == 0:
                _log.warning("history: record at t = %.3f s has non-finite entries (flags %d); %d flagged so far",
                             t, flags, self.flagged)
        self._times[slot] = t
        self._models[slot] = model_index
        self._head = (slot + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.appended += 1
        return flags

    def launch_append(self) -> None:
        """Enqueue the device side of the staged record (copy of the staging row, append kernel) on
        the current stream: no host synchronisation, capturable; does nothing on the device when
        no new record was staged since the last one."""
        if self._stage is not self._stage_cpu:
            wp.copy(self._stage, self._stage_cpu)
        wp.launch(
            _append_kernel,
            dim=1,
            inputs=[self.xi_dim, self._stage],
            outputs=[self._ring, self.t, self.state, self.command, self.model, self.latency, self.flag, self.xi],
            device=self.device,
        )

    # ------------------------------------------------------------------------------------------
    def _check_window_args(self, n_steps, dt, end) -> tuple[int, float, float]:
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps = {n_steps!r}: expected an integer >= 1 (model steps)")
        dt = float(dt)
        if not math.isfinite(dt) or dt <= 0.0:
            raise ValueError(f"dt = {dt!r}: the model step must be a positive finite time [s]")
        if self.size < 2:
            raise ValueError(f"the history holds {self.size} record(s); a window needs at least 2")
        first, last = self._times[self.start], self._times[(self._head - 1) % self.capacity]
        end = last if end is None else float(end)
        if not math.isfinite(end) or end > last + TIME_TOL or end < first - TIME_TOL:
            raise ValueError(f"end = {end!r} s lies outside the recorded span [{first}, {last}] s")
        return int(n_steps), dt, end

    def available(self, n_steps: int, dt: float, *, end: float | None = None, stride: int = 1) -> int:
        """How many windows (:meth:`windows`) fit into the records held and end at or before ``end``.

        ``end`` defaults to the last record's time. Windows that read a flagged record are counted
        here but come back invalid from :meth:`windows`.
        """
        n_steps, dt, end = self._check_window_args(n_steps, dt, end)
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"stride = {stride!r}: expected an integer >= 1 (records)")
        last = int(np.searchsorted(self.times(), end - n_steps * dt + TIME_TOL, side="right")) - 1
        return 0 if last < 0 else last // int(stride) + 1

    def windows(self, n_steps: int, dt: float, count: int, *, end: float | None = None, stride: int = 1,
                out: Windows | None = None, check: bool = True) -> Windows:
        """The ``count`` latest windows of ``n_steps`` model steps of ``dt``, oldest first (see the module docstring).

        Args:
            n_steps: N, model steps per window.
            dt: model step [s] (0.15 s).
            count: W, windows wanted; those that do not fit the history are returned invalid.
            end: no window ends after this time [s]; default the last record's time when the
                kernel runs (read on the device, so a launch captured in a CUDA graph gathers the
                latest windows each time the graph is replayed).
            stride: records between consecutive window starts (1 = every cycle).
            out: windows of the same (W, N, xi_dim) to fill instead of allocating new arrays.
            check: False skips the host-side checks of the recorded span (``end`` must be None):
                for a launch captured in a CUDA graph before the history holds a window; windows
                that do not fit come back invalid.

        Returns:
            :class:`Windows` on the history's device (check ``valid``; :meth:`available` counts them).

        Raises:
            ValueError: a bad argument, ``end`` outside the recorded span, or fewer than 2 records.
        """
        latest = end is None
        if check:
            n_steps, dt, end = self._check_window_args(n_steps, dt, end)
        elif not latest:
            raise ValueError("windows(check=False) gathers the latest windows only: end must be None")
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise ValueError(f"count = {count!r}: expected an integer >= 1 (windows)")
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"stride = {stride!r}: expected an integer >= 1 (records)")
        dev, w, xd = self.device, int(count), self.xi.shape[1]
        if out is None:
            out = Windows(
                x0=wp.empty((w, NX), dtype=wp.float32, device=dev),
                controls=wp.empty((w, n_steps, NU), dtype=wp.float32, device=dev),
                truth=wp.empty((w, n_steps, NX), dtype=wp.float32, device=dev),
                xi=wp.empty((w, xd), dtype=wp.float32, device=dev),
                t0=wp.empty(w, dtype=wp.float64, device=dev),
                valid=wp.empty(w, dtype=wp.int32, device=dev),
                has_xi=wp.empty(w, dtype=wp.int32, device=dev),
            )
        else:
            want = {"x0": (w, NX), "controls": (w, n_steps, NU), "truth": (w, n_steps, NX), "xi": (w, xd),
                    "t0": (w,), "valid": (w,), "has_xi": (w,)}
            for name, shape in want.items():
                got = tuple(getattr(out, name).shape)
                if got != shape:
                    raise ValueError(f"out.{name} has shape {got}, expected {shape}")
        wp.launch(
            _windows_kernel,
            dim=w,
            inputs=[n_steps, wp.float64(dt), int(stride), wp.float64(math.nan if latest else end), self._ring,
                    self.t, self.state, self.command, self.flag, self.xi],
            outputs=[out.x0, out.controls, out.truth, out.xi, out.t0, out.valid, out.has_xi],
            device=dev,
        )
        return out

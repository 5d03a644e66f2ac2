"""How the MPPI cycle's latency scales with the samples K and the horizon H, per model.

:func:`measure` times ``MPPIPlanner.step`` (state and path copy-in, the cycle: one captured graph,
a CUDA graph on CUDA, Warp's CPU graph on the CPU, and the command read-back; the planner's own
``CycleResult.latency``) on the cycle benchmarks' scene (:func:`ado_warp.profile.rough_scene`:
rough random map, path (0, 0) -> (6, 0.5) m, the car at rest at the origin) at these points:

* the K sweep: every K of ``ks`` at H = ``h_fixed`` (default 30, the paper's horizon);
* the H sweep: every H of ``hs`` at K = ``k_fixed`` (default 2000, the paper's samples); the point
  (k_fixed, h_fixed) of both sweeps is measured once;
* for M1, the point MPPI-Generic publishes: K = 2048, H = 100 (:data:`MPPI_GENERIC`), whose RTX 4090
  figure is 0.146 ms.

**Map size.** The config refuses a map whose half side is shorter than the rollouts' reach at the
target speed (``mppi.target_speed * H * mppi.dt``, :func:`ado_warp.config.check_map_reach`): with the
defaults (12.8 m map, 1.2 m/s, 0.15 s) H = 35 is the longest horizon. A point keeps the default map
where it suffices and otherwise gets the smallest ``map.size`` (whole cells of the default 0.05 m
resolution) that covers the reach (:func:`map_size_for`): 18 m at H = 50, 36 m at H = 100. The
target speed, the resolution and every other setting stay the defaults, so the planner plans as it
would in a run with that horizon; the map's size changes only where lookups land in memory.

Each point builds a fresh model and planner (timed: ``build_s`` = ``make_model`` +
``MPPIPlanner``, which captures the graph; ``first_step_s`` = the first cycle, which loads
any module not loaded yet), runs ``warmup`` untimed cycles, then ``repeats`` timed ones, all from the
same state (the warm start advances as in a run). :func:`table` writes the rows as markdown and
:func:`plot` draws two log-log panels (latency against K, against H) with OpenCV.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ado_warp.plot import MODEL_BGR

MODELS = ("m1", "m2", "m3")
K_GRID = (250, 500, 1000, 2000, 4000, 8000, 16000)
"""The issue's K sweep."""
H_GRID = (10, 20, 30, 50, 100)
"""The issue's H sweep."""
K_FIXED = 2000
"""K of the H sweep (the paper's samples)."""
H_FIXED = 30
"""H of the K sweep (the paper's horizon)."""
MPPI_GENERIC = {"model": "m1", "samples": 2048, "horizon": 100, "their_ms": 0.146,
                "note": "MPPI-Generic point; their RTX 4090 figure 0.146 ms"}  # fmt: skip
"""The point MPPI-Generic publishes (2048 samples, 100 steps) and its RTX 4090 latency [ms]."""
PATH = ((0.0, 0.0), (6.0, 0.5))
"""The benchmarks' global path [m]."""


@dataclass
class Point:
    """One measured (model, K, H).

    Attributes:
        model: "m1", "m2" or "m3"; ``impl`` its implementation ("kernel" for M1).
        samples: K; ``horizon``: H.
        sweeps: the sweeps the point belongs to: "K", "H", "mppi-generic".
        map_size: ``map.size`` of its scene [m] (see the module docstring).
        graph: whether the planner ran a captured CUDA graph.
        median_ms, p90_ms, mean_ms, min_ms: of the timed cycles' latency [ms].
        build_s: ``make_model`` + ``MPPIPlanner`` [s]; ``first_step_s``: the first cycle [s].
        repeats: timed cycles; ``warmup``: untimed cycles before them.
        latencies_ms: every timed cycle's latency [ms], in order.
        note: a label ("MPPI-Generic point; ..." for that point, else "").
    """

    model: str
    impl: str
    samples: int
    horizon: int
    sweeps: list[str]
    map_size: float
    graph: bool
    median_ms: float
    p90_ms: float
    mean_ms: float
    min_ms: float
    build_s: float
    first_step_s: float
    repeats: int
    warmup: int
    latencies_ms: list[float] = field(default_factory=list)
    note: str = ""


def map_size_for(horizon: int) -> float:
    """``map.size`` [m] for a horizon: the default where it covers the rollouts' reach at the
    default target speed, else the smallest whole number of default-resolution cells that does.

    Example: H = 100: reach 1.2 m/s * 100 * 0.15 s = 18 m, so 36 m (720 cells of 0.05 m).
    """
    from ado_warp.config import ConfigError, MapConfig, check_map_reach, make_section, rollout_reach

    mp = make_section("mppi", {"horizon": int(horizon)})
    base = MapConfig()
    try:
        check_map_reach(base, mp)
        return float(base.size)
    except ConfigError:
        pass
    reach = rollout_reach(mp)
    cells = math.ceil(2.0 * reach / base.resolution - 1e-9)
    while True:  # float rounding of the reach: add a cell until the check passes
        size = round(cells * base.resolution, 9)
        try:
            check_map_reach(MapConfig(size=size, resolution=base.resolution), mp)
            return size
        except ConfigError:
            cells += 1


def _positive_ints(name: str, values, lo: int) -> tuple[int, ...]:
    out = []
    for v in values:
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise ValueError(f"{name} = {list(values)!r}: every value must be an integer >= {lo}, got {v!r}")
        out.append(int(v))
    return tuple(out)


def grid(models: Sequence[str], ks: Sequence[int], hs: Sequence[int], *, k_fixed: int = K_FIXED,
         h_fixed: int = H_FIXED, mppi_generic: bool = True) -> list[tuple[str, int, int, list[str]]]:  # fmt: skip
    """The points :func:`measure` runs, in order: (model, K, H, sweeps).

    Per model: the K sweep (``ks`` at ``h_fixed``), then the H sweep (``hs`` at ``k_fixed``; a point
    already in the K sweep is not repeated, its sweeps list both); last, if ``mppi_generic`` and
    "m1" is among ``models``, the :data:`MPPI_GENERIC` point.

    Raises:
        ValueError: an unknown model, or a K < 2 or H < 1 (naming the argument).
    """
    models = tuple(models)
    bad = [m for m in models if m not in MODELS]
    if not models or bad:
        raise ValueError(f"models = {list(models)!r}: expected a non-empty list of {', '.join(MODELS)}")
    ks, hs = _positive_ints("ks", ks, 2), _positive_ints("hs", hs, 1)
    (k_fixed,), (h_fixed,) = _positive_ints("k_fixed", [k_fixed], 2), _positive_ints("h_fixed", [h_fixed], 1)
    points: dict[tuple[str, int, int], list[str]] = {}
    for m in dict.fromkeys(models):
        for k in dict.fromkeys(ks):
            points.setdefault((m, k, h_fixed), []).append("K")
        for h in dict.fromkeys(hs):
            points.setdefault((m, k_fixed, h), []).append("H")
    if mppi_generic and "m1" in models:
        g = MPPI_GENERIC
        points.setdefault((g["model"], g["samples"], g["horizon"]), []).append("mppi-generic")
    return [(m, k, h, s) for (m, k, h), s in points.items()]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def measure(models: Sequence[str] = MODELS, ks: Sequence[int] = K_GRID, hs: Sequence[int] = H_GRID, device=None,
            repeats: int = 20, warmup: int = 3, *, k_fixed: int = K_FIXED, h_fixed: int = H_FIXED,
            mppi_generic: bool = True, log: Callable[[str], None] | None = _stderr) -> list[Point]:  # fmt: skip
    """Time the planner cycle at every point of :func:`grid` (see the module docstring).

    Args:
        models: library model names.
        ks: K of the K sweep (each >= 2); ``hs``: H of the H sweep (each >= 1).
        device: Warp device ("cpu", "cuda:0"; None: Warp's default).
        repeats: timed cycles per point (>= 1); ``warmup``: untimed cycles first (>= 0).
        k_fixed: K of the H sweep; ``h_fixed``: H of the K sweep.
        mppi_generic: add the :data:`MPPI_GENERIC` point for M1.
        log: called with one progress line per point (None: silent).

    Returns:
        One :class:`Point` per point, in :func:`grid` order.

    Raises:
        ValueError: a bad argument (named), or a setting the config refuses (e.g. a map over 4096
            cells per side).
    """
    import warp as wp

    from ado_warp.config import ConfigError, MapConfig, make_config
    from ado_warp.models import make_model
    from ado_warp.planner import MPPIPlanner
    from ado_warp.profile import rough_scene

    if isinstance(repeats, bool) or int(repeats) != repeats or repeats < 1:
        raise ValueError(f"repeats = {repeats!r}: need an integer >= 1")
    if isinstance(warmup, bool) or int(warmup) != warmup or warmup < 0:
        raise ValueError(f"warmup = {warmup!r}: need an integer >= 0")
    points = grid(models, ks, hs, k_fixed=k_fixed, h_fixed=h_fixed, mppi_generic=mppi_generic)
    for _, k, h, _ in points:  # every point's config first, so a refused one stops the run before any timing
        try:
            size = map_size_for(h)
        except ConfigError as e:
            raise ConfigError(f"point K = {k}, H = {h}: {e}") from None
        try:
            make_config(mppi={"samples": k, "horizon": h}, map={"size": size})
        except ConfigError as e:
            raise ConfigError(f"point K = {k}, H = {h} (map.size = {size:g} m to cover the rollouts' reach): {e}") from None
    device = str(wp.get_device(device))
    rows = []
    for i, (name, k, h, sweeps) in enumerate(points, 1):
        size = map_size_for(h)
        cfg, terrain, x0, _ = rough_scene(device, k, h, map_size=None if size == MapConfig().size else size)
        t = time.perf_counter()
        model = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device)
        planner = MPPIPlanner(cfg, model, terrain)
        wp.synchronize_device(device)
        build_s = time.perf_counter() - t
        planner.set_path(PATH)
        t = time.perf_counter()
        planner.step(x0)
        first_s = time.perf_counter() - t
        for _ in range(int(warmup)):
            planner.step(x0)
        lat = [planner.step(x0).latency * 1e3 for _ in range(int(repeats))]
        row = Point(
            model=name,
            impl=getattr(model, "impl", "kernel"),
            samples=k,
            horizon=h,
            sweeps=list(sweeps),
            map_size=float(cfg.map.size),
            graph=bool(planner.use_graph),
            median_ms=float(np.median(lat)),
            p90_ms=float(np.percentile(lat, 90)),
            mean_ms=statistics.fmean(lat),
            min_ms=min(lat),
            build_s=build_s,
            first_step_s=first_s,
            repeats=int(repeats),
            warmup=int(warmup),
            latencies_ms=lat,
            note=MPPI_GENERIC["note"] if "mppi-generic" in sweeps else "",
        )
        rows.append(row)
        del planner, model, terrain
        if log is not None:
            log(f"[{i}/{len(points)}] {name} K = {k} H = {h} ({'+'.join(sweeps)} sweep, map {row.map_size:g} m, "
                f"graph {'yes' if row.graph else 'no'}): median {row.median_ms:.3f} ms, p90 {row.p90_ms:.3f} ms, "
                f"build {build_s:.2f} s, first step {first_s:.2f} s")  # fmt: skip
    return rows


def to_json(rows: Sequence[Point], meta: dict | None = None) -> str:
    """JSON text: ``{"meta": meta, "rows": [...]}`` (times in ms and s as in :class:`Point`)."""
    return json.dumps({"meta": dict(meta or {}), "rows": [asdict(r) for r in rows]}, indent=1)


def _yn(b: bool) -> str:
    return "yes" if b else "no"


def table(rows: Sequence[Point], meta: dict | None = None) -> str:
    """Markdown: a header on what was timed, one line per point, and the MPPI-Generic comparison.

    Args:
        rows: from :func:`measure`.
        meta: e.g. :func:`ado_warp.provenance.device_info` (device, device_name, warp), shown in the header.
    """
    meta = dict(meta or {})
    lines = ["## MPPI cycle latency against K and H", ""]
    if meta:
        lines += [f"Device: {meta.get('device', '?')} ({meta.get('device_name', '?')}), Warp {meta.get('warp', '?')}.", ""]
    runs = {(r.repeats, r.warmup) for r in rows}
    if len(runs) == 1:
        (n, w), = runs
        lines += [f"{n} timed cycles per point after {w} warm-up cycles, from one state.", ""]
    elif runs:
        lines += ["Timed and warm-up cycles differ between points (`repeats`, `warmup` in the JSON); from one state.", ""]
    lines += [
        "Latency: `MPPIPlanner.step` wall time (state and path copy-in, the cycle, one captured graph where "
        "graph = yes, and the command read-back). Build: `make_model` + `MPPIPlanner` (graph capture); "
        "first step: the first cycle (loads any module not loaded yet).",
        "",
        "Map: the default map.size (12.8 m) where half of it covers the rollouts' reach, mppi.target_speed * H * "
        "mppi.dt (1.2 m/s * H * 0.15 s); past H = 35 the smallest map that does (2 * reach, whole 0.05 m cells), "
        "with the target speed and every other setting at their defaults.",
        "",
        "| model | impl | K | H | sweep | map.size m | graph | median ms | p90 ms | build s | first step s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r.model} | {r.impl} | {r.samples} | {r.horizon} | {', '.join(r.sweeps)} | {r.map_size:g} | "
                     f"{_yn(r.graph)} | {r.median_ms:.3f} | {r.p90_ms:.3f} | {r.build_s:.2f} | {r.first_step_s:.2f} |")  # fmt: skip
    gen = [r for r in rows if "mppi-generic" in r.sweeps]
    if gen:
        r, g = gen[0], MPPI_GENERIC
        lines += ["", f"{r.note}: {r.model} at K = {r.samples}, H = {r.horizon} takes {r.median_ms:.3f} ms (median; "
                  f"p90 {r.p90_ms:.3f} ms) here, {r.median_ms / g['their_ms']:.2f} x their {g['their_ms']} ms; their "
                  "figure is for their own dynamics on an RTX 4090, this one for M1 on the device above."]  # fmt: skip
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------- plot
PLOT_W, PLOT_H = 1200, 580
"""Size of the PNG [px]."""
TITLE_H = 40
LEGEND_H = 44
PANEL_W = PLOT_W // 2
_MARGIN = {"left": 78, "right": 22, "top": 40, "bottom": 62}
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_AA = cv2.LINE_AA
_BLACK, _GREY, _GRID = (0, 0, 0), (90, 90, 90), (225, 225, 225)
OURS_BGR = (0, 160, 0)
"""Marker colour of this run's MPPI-Generic point."""
THEIRS_BGR = (0, 0, 220)
"""Marker colour of MPPI-Generic's published figure."""


def plot_areas() -> list[tuple[int, int, int, int]]:
    """The two panels' data areas (x0, y0, x1, y1) [px], latency against K then against H."""
    top = TITLE_H + _MARGIN["top"]
    bottom = PLOT_H - LEGEND_H - _MARGIN["bottom"]
    return [(p * PANEL_W + _MARGIN["left"], top, (p + 1) * PANEL_W - _MARGIN["right"], bottom) for p in range(2)]


def _text(img, text, org, scale=0.45, color=_BLACK):
    cv2.putText(img, text, (int(org[0]), int(org[1])), _FONT, scale, color, 1, _AA)


def _log_range(values: Sequence[float]) -> tuple[float, float]:
    """log10 range padded by 8% each side (a factor of 2 each side for one value)."""
    lv = [math.log10(v) for v in values if v > 0 and math.isfinite(v)]
    if not lv:
        return -1.0, 1.0
    lo, hi = min(lv), max(lv)
    if hi - lo < 1e-9:
        return lo - 0.3, hi + 0.3
    pad = 0.08 * (hi - lo)
    return lo - pad, hi + pad


def _y_ticks(lo: float, hi: float) -> list[float]:
    """1-2-5 ticks inside [10^lo, 10^hi] (1-9 where that gives fewer than 3; else 4 evenly spaced
    in log, rounded to 3 significant digits)."""
    for mant in ((1, 2, 5), tuple(range(1, 10))):
        ticks = [m * 10.0**e for e in range(math.floor(lo) - 1, math.ceil(hi) + 1) for m in mant]
        ticks = [t for t in ticks if lo <= math.log10(t) <= hi]
        if len(ticks) >= 3:
            return ticks
    ticks = [float(f"{10.0**v:.3g}") for v in np.linspace(lo, hi, 6)[1:-1]]
    return [t for t in dict.fromkeys(ticks) if lo <= math.log10(t) <= hi]


def _panel(img, area, series: dict, xs_all, xlabel: str, title: str, extra: list[tuple] = ()) -> None:
    """One log-log panel: grid, ticks, axis labels, a line per model (median, p90 whisker)."""
    x0, y0, x1, y1 = area
    ys = [v for pts in series.values() for (_, med, p90) in pts for v in (med, p90)] + [e[1] for e in extra]
    xs = list(xs_all) + [e[0] for e in extra]
    xlo, xhi = _log_range(xs)
    ylo, yhi = _log_range(ys)

    def px(x, y):
        u = x0 + (math.log10(x) - xlo) / (xhi - xlo) * (x1 - x0)
        v = y1 - (math.log10(y) - ylo) / (yhi - ylo) * (y1 - y0)
        return int(round(u)), int(round(v))

    (tw, _), _ = cv2.getTextSize(title, _FONT, 0.55, 1)
    _text(img, title, ((x0 + x1 - tw) // 2, y0 - 14), 0.55)
    for t in _y_ticks(ylo, yhi):
        v = px(10.0**xlo, t)[1]
        cv2.line(img, (x0, v), (x1, v), _GRID, 1)
        cv2.line(img, (x0 - 5, v), (x0, v), _BLACK, 1)
        lab = f"{t:g}"
        (lw, lh), _ = cv2.getTextSize(lab, _FONT, 0.4, 1)
        _text(img, lab, (x0 - 8 - lw, v + lh // 2), 0.4)
    last_right = -1e9
    for t in sorted(set(xs)):
        u, _ = px(t, 10.0**ylo)
        cv2.line(img, (u, y0), (u, y1), _GRID, 1)
        cv2.line(img, (u, y1), (u, y1 + 5), _BLACK, 1)
        lab = f"{t:g}"
        (lw, lh), _ = cv2.getTextSize(lab, _FONT, 0.4, 1)
        if u - lw / 2 > last_right + 4:  # skip a label that would overlap the previous one
            _text(img, lab, (u - lw // 2, y1 + 8 + lh), 0.4)
            last_right = u + lw / 2
    cv2.rectangle(img, (x0, y0), (x1, y1), _BLACK, 1)
    (lw, _), _ = cv2.getTextSize(xlabel, _FONT, 0.48, 1)
    _text(img, xlabel, ((x0 + x1 - lw) // 2, y1 + 46), 0.48)
    ylabel = "cycle latency [ms] (median, bar to p90)"
    (lw, lh), _ = cv2.getTextSize(ylabel, _FONT, 0.45, 1)
    band = np.full((lh + 8, lw + 4, 3), 255, np.uint8)
    _text(band, ylabel, (2, lh + 2), 0.45)
    band = cv2.rotate(band, cv2.ROTATE_90_COUNTERCLOCKWISE)
    bx, by = x0 - 70, (y0 + y1 - band.shape[0]) // 2
    if by >= 0 and by + band.shape[0] <= img.shape[0]:
        img[by : by + band.shape[0], bx : bx + band.shape[1]] = np.minimum(img[by : by + band.shape[0], bx : bx + band.shape[1]], band)
    if not series and not extra:
        _text(img, "no points", ((x0 + x1) // 2 - 40, (y0 + y1) // 2), 0.6, _GREY)
    for name, pts in series.items():
        c = MODEL_BGR.get(name, (120, 120, 120))
        pts = sorted(pts)
        p = [px(x, m) for x, m, _ in pts]
        for a, b in zip(p[:-1], p[1:]):
            cv2.line(img, a, b, c, 2, _AA)
        for (x, m, q), (u, v) in zip(pts, p):
            _, w = px(x, q)
            cv2.line(img, (u, v), (u, w), c, 1, _AA)
            cv2.line(img, (u - 4, w), (u + 4, w), c, 1, _AA)
            cv2.circle(img, (u, v), 4, c, -1, _AA)
    for x, y, kind in extra:
        u, v = px(x, y)
        if kind == "ours":
            cv2.drawMarker(img, (u, v), OURS_BGR, cv2.MARKER_STAR, 16, 2, _AA)
        else:
            cv2.drawMarker(img, (u, v), THEIRS_BGR, cv2.MARKER_TILTED_CROSS, 14, 2, _AA)


def plot(rows: Sequence[Point], path, meta: dict | None = None) -> Path:
    """Two log-log panels as a PNG of :data:`PLOT_W` x :data:`PLOT_H` px: median latency (bar to
    p90) against K (the K sweep's points) and against H (the H sweep's), a line per model; on the
    H panel the MPPI-Generic point (star) and their RTX 4090 figure (cross).

    Args:
        rows: from :func:`measure`.
        path: the PNG to write (must end in .png; folders are created).
        meta: e.g. :func:`ado_warp.provenance.device_info`, named in the title.

    Returns:
        The path written.
    """
    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"path {str(out)!r} must end in .png")
    img = np.full((PLOT_H, PLOT_W, 3), 255, np.uint8)
    meta = dict(meta or {})
    title = "MPPI cycle latency (MPPIPlanner.step)"
    if meta:
        title += f" on {meta.get('device', '?')} ({meta.get('device_name', '?')})"
    _text(img, title, (12, 27), 0.62)
    kser: dict[str, list] = {}
    hser: dict[str, list] = {}
    kh = sorted({r.horizon for r in rows if "K" in r.sweeps})
    hk = sorted({r.samples for r in rows if "H" in r.sweeps})
    for r in rows:
        if "K" in r.sweeps:
            kser.setdefault(r.model, []).append((r.samples, r.median_ms, r.p90_ms))
        if "H" in r.sweeps:
            hser.setdefault(r.model, []).append((r.horizon, r.median_ms, r.p90_ms))
    extra = []
    gen = [r for r in rows if "mppi-generic" in r.sweeps]
    if gen:
        extra = [(gen[0].horizon, gen[0].median_ms, "ours"), (MPPI_GENERIC["horizon"], MPPI_GENERIC["their_ms"], "theirs")]
    areas = plot_areas()
    ktitle = "against K" + (f" (H = {', '.join(map(str, kh))})" if kh else "")
    htitle = "against H" + (f" (K = {', '.join(map(str, hk))})" if hk else "")
    _panel(img, areas[0], kser, [x for p in kser.values() for x, _, _ in p], "K, sampled control sequences", ktitle)
    _panel(img, areas[1], hser, [x for p in hser.values() for x, _, _ in p], "H, model steps per rollout", htitle, extra)
    # legend band
    y = PLOT_H - LEGEND_H // 2 + 5
    x = 20
    models = list(dict.fromkeys(r.model for r in rows))
    for m in models:
        c = MODEL_BGR.get(m, (120, 120, 120))
        cv2.line(img, (x, y - 5), (x + 28, y - 5), c, 2, _AA)
        cv2.circle(img, (x + 14, y - 5), 4, c, -1, _AA)
        _text(img, m, (x + 36, y))
        x += 90
    if gen:
        cv2.drawMarker(img, (x + 8, y - 5), OURS_BGR, cv2.MARKER_STAR, 16, 2, _AA)
        lab = f"this run: M1, K = {MPPI_GENERIC['samples']}, H = {MPPI_GENERIC['horizon']} (MPPI-Generic point)"
        _text(img, lab, (x + 22, y))
        x += 30 + cv2.getTextSize(lab, _FONT, 0.45, 1)[0][0]
        cv2.drawMarker(img, (x + 8, y - 5), THEIRS_BGR, cv2.MARKER_TILTED_CROSS, 14, 2, _AA)
        _text(img, f"MPPI-Generic, RTX 4090: {MPPI_GENERIC['their_ms']} ms", (x + 22, y))
    cv2.line(img, (0, TITLE_H - 1), (PLOT_W - 1, TITLE_H - 1), (200, 200, 200), 1)
    cv2.line(img, (0, PLOT_H - LEGEND_H), (PLOT_W - 1, PLOT_H - LEGEND_H), (200, 200, 200), 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"could not write PNG {str(out)!r}")
    return out

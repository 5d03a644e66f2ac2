"""The plan of a dynamics data set: its courses, their train / val / test split, and its runs.

Courses (:func:`data_courses`): single-class courses of every terrain class at several reliefs
(:func:`ado_warp.terrain_courses.make_terrain_course`), procedural mixed courses
(:func:`ado_warp.courses.make_mixed_course`, seeds >= 1: seed 0 is the default evaluation course)
and scaled Verti-Bench worlds (:func:`ado_warp.courses.load_verti_bench`) when their folder is
given. Courses are split into train / val / test by course (:func:`assign_splits`), never by
sample, so a split's terrain is unseen by the others. Runs (:func:`plan_runs`): per course a few
runs, policies alternating, each with its own seed and file path.

All of it is plain data, deterministic and cheap (a course is built only by
:meth:`CourseSpec.build`); :mod:`ado_warp.dataset` drives the runs and re-exports these names.
"""

from __future__ import annotations

import hashlib
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ado_warp.course import Course
from ado_warp.terrain_classes import CLASSES

__all__ = [
    "POLICIES",
    "DEFAULT_RELIEFS",
    "SMALL_RELIEFS",
    "VERTI_BENCH_RELIEF",
    "CourseSpec",
    "RunSpec",
    "data_courses",
    "assign_splits",
    "plan_runs",
]

POLICIES = ("explore", "mppi")
"""Driving policies of a run."""
DEFAULT_RELIEFS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
"""Relief bounds [m] of the single-class courses (one course per class and relief)."""
SMALL_RELIEFS = (0.0, 0.15, 0.3)
"""Relief bounds [m] of the ``small`` data set's courses."""
VERTI_BENCH_RELIEF = 0.5
"""Relief bound [m] of the scaled Verti-Bench worlds (``load_verti_bench(max_relief=...)``): the
top relief of the single-class courses. Most worlds keep their true slopes at this bound (their
relief at the 1/8 horizontal scale is 0.2-0.55 m); the steep "high" ones are mostly explored, as
they rarely have a drivable route for the MPPI runs."""


@dataclass(frozen=True)
class CourseSpec:
    """How to build one data-set course.

    Attributes:
        id: unique course id (the course name; also the folder of its runs).
        group: stratum of the split assignment ("terrain:<class>", "mixed",
            "verti_bench:<difficulty>").
        kind: "terrain", "mixed" or "verti_bench".
        params: keyword arguments of the builder (JSON-able): for "terrain" those of
            :func:`make_terrain_course`, for "mixed" those of :func:`make_mixed_course`, for
            "verti_bench" ``world_dir`` (a path), ``size`` and ``max_relief``.
    """

    id: str
    group: str
    kind: str
    params: dict = field(default_factory=dict)

    def build(self) -> Course:
        """Build the course (deterministic). A Verti-Bench world uses the first of its start/goal
        pairs with a drivable route (:func:`find_route` on the full-resolution grid), stored in
        ``meta["route"]``; pair 0 and route None if none has one (``meta["pair"]``)."""
        from ado_warp import courses as cs
        from ado_warp.terrain_courses import make_terrain_course

        if self.kind == "terrain":
            c = make_terrain_course(**self.params)
        elif self.kind == "mixed":
            c = cs.make_mixed_course(**self.params)
        elif self.kind == "verti_bench":
            p = dict(self.params)
            world = Path(p.pop("world_dir"))
            c = None
            for pair in range(10):
                try:
                    cand = cs.load_verti_bench(world, pair=pair, **p)
                except ValueError:
                    break
                c = c or cand
                route = cs.find_route(cand, stride=1)  # full resolution: the worlds' passages are narrow
                if route is not None:
                    c = cand
                    c.meta["route"] = [[float(x), float(y)] for x, y in route]
                    break
            if c is None:
                c = cs.load_verti_bench(world, **p)
            c.meta.setdefault("route", None)
        else:
            raise ValueError(f"course spec {self.id!r}: unknown kind {self.kind!r}")
        c.name = self.id
        return c

    def to_json(self) -> dict:
        """The spec as a JSON-able dict (``world_dir`` reduced to its folder name, so data files
        hold no machine paths)."""
        params = dict(self.params)
        if "world_dir" in params:
            params["world_dir"] = Path(params["world_dir"]).name
        return {"id": self.id, "group": self.group, "kind": self.kind, "params": params}

    @classmethod
    def from_json(cls, d: dict, *, verti_bench: str | Path | None = None) -> CourseSpec:
        """The spec of :meth:`to_json` (as stored in ``courses.json`` and ``/episode``).

        Args:
            d: the dict.
            verti_bench: Verti-Bench data root (or its ``worlds`` folder) that a "verti_bench"
                spec's world folder name is resolved against.

        Raises:
            ValueError: a "verti_bench" spec without ``verti_bench``.
        """
        params = dict(d["params"])
        if d["kind"] == "verti_bench":
            if verti_bench is None:
                raise ValueError(f"course spec {d['id']!r}: a Verti-Bench world needs the verti_bench data root")
            root = Path(verti_bench)
            base = root / "worlds" if (root / "worlds").is_dir() else root
            params["world_dir"] = str(base / Path(params["world_dir"]).name)
        return cls(d["id"], d["group"], d["kind"], params)


def _verti_bench_worlds(root: str | Path | None) -> list[Path]:
    """World folders under a Verti-Bench data root (``<root>/worlds/NNN`` or ``<root>/NNN``), sorted."""
    if root is None:
        return []
    root = Path(root)
    base = root / "worlds" if (root / "worlds").is_dir() else root
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and (p / "height.bmp").is_file())


def data_courses(
    *,
    seed: int = 0,
    small: bool = False,
    verti_bench: str | Path | None = None,
    n_seeds: int = 2,
    n_mixed: int = 12,
    n_verti_bench: int = 36,
    reliefs: Sequence[float] | None = None,
) -> list[CourseSpec]:
    """The courses of a data set.

    * ``n_seeds`` :func:`make_terrain_course` per terrain class and relief (``reliefs``, default
      ``DEFAULT_RELIEFS``; 8 m, 0.05 m cells; course seeds ``seed, seed + 1, ..``), so every
      class has several courses in each split;
    * ``n_mixed`` mixed courses, seeds ``100 * seed + 1 ..`` (never seed 0, the default course);
    * ``n_verti_bench`` Verti-Bench worlds spread evenly over the sorted world folders under
      ``verti_bench`` (skipped when None or absent), scaled to 8 m and at most
      ``VERTI_BENCH_RELIEF``; grouped by their ``difficulty`` file (low, mid, high) for the split.

    ``small``: the single-class courses only, at ``SMALL_RELIEFS`` on 5 m courses (18 courses).

    Args:
        seed: base seed of the courses.
        small: the small set (tests, smoke runs).
        verti_bench: Verti-Bench data root (holding ``worlds/``) or its ``worlds`` folder.
        n_seeds: courses (seeds) per terrain class and relief (the small set: 1).
        n_mixed: number of mixed courses.
        n_verti_bench: number of Verti-Bench worlds (at most all of them).
        reliefs: relief bounds [m] of the single-class courses.

    Returns:
        Course specs in a fixed order.
    """
    specs = []
    size = 5.0 if small else 8.0
    rel = tuple(SMALL_RELIEFS if small else (reliefs if reliefs is not None else DEFAULT_RELIEFS))
    if n_seeds < 1:
        raise ValueError(f"n_seeds = {n_seeds}: need at least 1 course per class and relief")
    for c in CLASSES:
        for r in rel:
            for cs in range(int(seed), int(seed) + (1 if small else int(n_seeds))):
                cid = f"terrain-{c.name}-r{float(r):.2f}-s{cs}"
                specs.append(
                    CourseSpec(
                        cid, f"terrain:{c.name}", "terrain", {"label": c.name, "relief": float(r), "seed": cs, "size": size}
                    )
                )
    if small:
        return specs
    for i in range(n_mixed):
        s = 100 * int(seed) + 1 + i
        specs.append(CourseSpec(f"mixed-{s}", "mixed", "mixed", {"seed": s}))
    worlds = _verti_bench_worlds(verti_bench)
    n = min(n_verti_bench, len(worlds))
    for i in range(n):
        w = worlds[(i * len(worlds)) // n]
        diff = (w / "difficulty").read_text().strip() if (w / "difficulty").is_file() else ""
        specs.append(
            CourseSpec(
                f"verti-bench-{w.name}",
                f"verti_bench:{diff}" if diff else "verti_bench",
                "verti_bench",
                {"world_dir": str(w), "size": 8.0, "max_relief": VERTI_BENCH_RELIEF},
            )
        )
    return specs


def _rank_key(course_id: str) -> str:
    return hashlib.sha1(course_id.encode()).hexdigest()


def assign_splits(specs: Sequence[CourseSpec], *, val_fraction: float = 0.15, test_fraction: float = 0.15) -> dict[str, str]:
    """Assign each course to a split, stratified by ``spec.group``.

    Within a group the courses are ordered by the SHA-1 of their id; the first
    ``max(1, round(test_fraction * n))`` go to test, the next ``max(1, round(val_fraction * n))``
    to val, the rest to train. A group of fewer than 3 courses goes to train. So the assignment
    is deterministic, disjoint, and every group of at least 3 courses (each dominant terrain
    class, the mixed courses, the Verti-Bench worlds) appears in every split.

    Args:
        specs: the courses.
        val_fraction: share of each group for validation.
        test_fraction: share of each group for testing.

    Returns:
        ``{course id: "train" | "val" | "test"}``.

    Raises:
        ValueError: duplicate course ids or fractions out of range.
    """
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise ValueError(f"val_fraction = {val_fraction}, test_fraction = {test_fraction}: need each in [0, 1), sum < 1")
    ids = [s.id for s in specs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ValueError(f"duplicate course ids: {dup}")
    groups: dict[str, list[str]] = {}
    for s in specs:
        groups.setdefault(s.group, []).append(s.id)
    out = {}
    for members in groups.values():
        members = sorted(members, key=_rank_key)
        n = len(members)
        if n < 3:
            out.update({m: "train" for m in members})
            continue
        n_test = max(1, round(test_fraction * n))
        n_val = max(1, round(val_fraction * n))
        for j, m in enumerate(members):
            out[m] = "test" if j < n_test else "val" if j < n_test + n_val else "train"
    return out


@dataclass(frozen=True)
class RunSpec:
    """One run: a course, a policy, a seed and a step budget, written to ``out_dir / path``.

    Attributes:
        course: the course spec.
        split: "train", "val" or "test".
        index: run index on this course.
        policy: "explore" or "mppi" (a course without a route falls back to "explore").
        seed: run seed (commands, starts, planner noise).
        steps: model steps of the run (over all its episodes).
        episode_steps: most steps of one episode.
        path: file path relative to the data-set folder.
    """

    course: CourseSpec
    split: str
    index: int
    policy: str
    seed: int
    steps: int
    episode_steps: int
    path: str


def plan_runs(
    specs: Sequence[CourseSpec],
    splits: dict[str, str],
    *,
    runs_per_course: int,
    steps: int,
    episode_steps: int = 200,
    seed: int = 0,
) -> list[RunSpec]:
    """The runs of a data set: ``runs_per_course`` per course, policies alternating.

    Run ``r`` of the ``i``-th course uses ``POLICIES[(r + i) % 2]``, so two runs per course give
    one of each and one run per course alternates over the courses. The run seed is drawn from
    ``(seed, crc32(course id), r)``.

    Args:
        specs: the courses.
        splits: the split of each course (:func:`assign_splits`).
        runs_per_course: runs per course, >= 1.
        steps: model steps per run, >= 1.
        episode_steps: most steps of one episode, >= 1.
        seed: base seed.
    """
    if runs_per_course < 1 or steps < 1 or episode_steps < 1:
        raise ValueError(
            f"runs_per_course = {runs_per_course}, steps = {steps}, episode_steps = {episode_steps}: each must be >= 1"
        )
    runs = []
    for i, spec in enumerate(specs):
        for r in range(runs_per_course):
            ss = np.random.SeedSequence([int(seed), zlib.crc32(spec.id.encode()), r])
            run_seed = int(ss.generate_state(1, np.uint32)[0] & 0x7FFFFFFF)
            split = splits[spec.id]
            path = f"{split}/{spec.id}/run{r:02d}.mcap"
            runs.append(RunSpec(spec, split, r, POLICIES[(r + i) % 2], run_seed, int(steps), int(episode_steps), path))
    return runs

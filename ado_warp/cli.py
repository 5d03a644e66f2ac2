"""Command line: ``ado-warp sim`` (the main job), ``ado-warp models``, ``ado-warp eval-models``,
``ado-warp calibrate-semantics`` and ``ado-warp build-kernels``."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ado_warp import __version__
from ado_warp.config import ConfigError, load_config

EXIT_CODES = """exit codes:
  0    ado-warp sim: goal reached; other commands: succeeded
  1    ado-warp sim: goal not reached (rollover, stuck, off the map, timeout)
  2    bad input (option, config, course or file), named on stderr
  130  interrupted (Ctrl-C); ado-warp sim still writes the log, plot and summary of what it drove"""


def _sim(args) -> int:
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    from ado_warp.models import REGISTRY
    from ado_warp.courses import load_course
    from ado_warp.sim import run_sim, sim_config

    if args.model not in REGISTRY:
        raise ConfigError(f"--model {args.model!r}: known models are {sorted(REGISTRY)}")
    cfg = sim_config(load_config(args.config), samples=args.samples, seed=args.seed, course=args.course, max_time=args.max_time,
                     latency="off" if args.no_latency else None, latency_profile=args.latency_profile)
    if args.competence is not None and args.ado == "off":
        raise ConfigError(f"--competence {args.competence}: needs --ado reactive or proactive")
    for opt, val in (("--semantics", args.semantics), ("--encoder", args.encoder)):
        if val is not None and args.ado != "proactive":
            raise ConfigError(f"{opt} {val}: needs --ado proactive")
        if val is not None and not Path(val).is_file():
            raise ConfigError(f"{opt} {val}: no such file")
    from ado_warp.aot import ENV_VAR, kernels_dir_from_env

    kernels = args.kernels if args.kernels is not None else kernels_dir_from_env()
    if kernels is not None and not Path(kernels).is_dir():
        raise ConfigError(f"{'--kernels' if args.kernels is not None else ENV_VAR} {kernels}: no such folder "
                          "(make one with ado-warp build-kernels)")
    vb = {k: v for k, v in (("size", args.vb_size), ("max_relief", args.vb_relief)) if v is not None}
    spec, every = cfg.sim.course, args.pair == "all"
    if every:
        from ado_warp.courses import verti_bench_pair_count

        if not Path(spec).is_dir():
            raise ConfigError(f"--pair all: only for a Verti-Bench world folder, not course {spec!r}")
    pairs = range(verti_bench_pair_count(spec)) if every else [args.pair]
    base = Path(args.out) if args.out else Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
    done = {}  # pair -> SimResult, or the error that kept it from running (no drivable route)
    for pair in pairs:
        try:
            course = load_course(spec, seed=cfg.sim.seed, pair=pair, **vb)
        except ValueError as e:
            if pair is None and not vb:
                raise
            raise ConfigError(f"--pair / --vb-size / --vb-relief: {e}") from None
        for note in course.meta.get("notes", []) if course.meta else []:
            print(f"note: {note}")
        try:
            out = base / f"pair-{pair}" if every else base
            result = run_sim(cfg, course=course, model=args.model, device=args.device, out_dir=out, progress=not args.no_progress,
                             ado=args.ado, competence=args.competence, semantics=args.semantics, encoder=args.encoder,
                             kernels=kernels)
        except ValueError as e:
            if not every:
                raise
            print(f"pair {pair}: not run: {e}")
            done[pair] = e
            continue
        done[pair] = result
        print(result.table())
        print(f"log:     {result.files['log']}  (open in Foxglove)")
        print(f"plot:    {result.files['plot']}")
        print(f"summary: {result.files['summary']}")
        if "competence" in result.files:
            print(f"competence: {result.files['competence']}")
        if "semantics" in result.files:
            print(f"semantic map: {result.files['semantics']}")
        print(f"results in {result.out_dir}")
    ok = [p for p, r in done.items() if not isinstance(r, Exception) and r.reached_goal]
    if every:
        print(f"{spec}: {len(ok)} of {len(done)} pairs reached the goal")
        for p, r in done.items():
            ran = not isinstance(r, Exception)
            line = f"{r.outcome}  {r.traversal_time:.2f} s  {r.path_length:.2f} m  {r.out_dir}" if ran else f"not run: {r}"
            print(f"pair {p}: {line}")
    if any(not isinstance(r, Exception) and r.outcome == "interrupted" for r in done.values()):
        return 130
    return 0 if len(ok) == len(done) else 1


def _pair_arg(text: str) -> int | str:
    """``--pair``: a pair number or "all" (the range is checked against the world's config)."""
    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a start/goal pair number (0, 1, ...) or all") from None


def _models(args) -> int:
    from ado_warp.model_cards import library_entries

    if args.record_bench:
        import shlex
        from pathlib import Path

        from ado_warp.model_cards import record_benchmark_latency, write_model_cards
        from ado_warp.models.m2 import DEFAULT_WEIGHTS

        target = Path(args.weights_dir) if args.weights_dir else DEFAULT_WEIGHTS.parent
        cmd = "ado-warp models --record-bench " + shlex.quote(Path(args.record_bench).name)
        print(f"recorded: {record_benchmark_latency(args.record_bench, target, command=cmd)}")
        for p in write_model_cards(target):
            print(f"card:     {p}")
    rows = library_entries(args.weights_dir)
    head = ("model", "rollout", "params", "weights", "size", "val e", "test e", "test e rough", "latency")
    table = [head]
    for r in rows:
        size = f"{r['size_bytes'] / 1024:.1f} KiB" if r["size_bytes"] is not None else "-"
        lat = f"{r['latency_ms']:.2f} ms ({r['latency_device']})" if r["latency_ms"] is not None else "not recorded"
        table.append((
            r["name"], "sequential" if r["sequential"] else "parallel", f"{r['params']:,}", r["weights"] or "none (no weights)",
            size, *(f"{r[k]:.3f}" if r[k] is not None else "-" for k in ("val_e", "test_e", "test_e_rough")), lat,
        ))  # fmt: skip
    widths = [max(len(str(row[i])) for row in table) for i in range(len(head))]
    for j, row in enumerate(table):
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip())
        if j == 0:
            print("  ".join("-" * w for w in widths))
    print("val e: discounted open-loop error (lam 0.9, 30 steps) on the val split at training; test e / test e rough: "
          "all / rough test windows and latency: one K x 30 rollout, as recorded by `ado-warp eval-models --record`.")
    return 0


def _eval_models(args) -> int:
    import shlex
    from pathlib import Path

    import warp as wp

    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    from ado_warp.evaluation import evaluate_models
    from ado_warp.model_cards import record_library, write_model_cards
    from ado_warp.report import comparison_table, markdown_table
    from ado_warp.models import REGISTRY
    from ado_warp.models.m2 import DEFAULT_WEIGHTS

    models = [m.strip().lower() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in REGISTRY]
    if unknown:
        raise ConfigError(f"--models: unknown {unknown}; known models are {sorted(REGISTRY)}")
    if args.samples < 1 or args.stride < 1 or args.repeats < 1:
        raise ConfigError(f"--samples {args.samples}, --stride {args.stride}, --repeats {args.repeats}: each must be >= 1")
    data = Path(args.data)
    if not data.is_dir():
        raise FileNotFoundError(f"--data {data}: no such data-set folder (make one with scripts/gen_data.py)")
    wdir = Path(args.weights_dir) if args.weights_dir else None
    weights = None
    if wdir is not None:
        weights = {m: str(wdir / f"{m}.npz") for m in models if m != "m1"}
        for m, f in weights.items():
            if not Path(f).is_file():
                raise FileNotFoundError(f"--weights-dir {wdir}: no {m}.npz")
    device = args.device
    if device is None:
        device = "cuda:0" if wp.is_cuda_available() else "cpu"
    report = evaluate_models(
        data, args.out, models=models, split=args.split, device=device, samples=args.samples, stride=args.stride,
        max_windows=args.max_windows, weights=weights, latency_repeats=args.repeats, progress=not args.no_progress,
        maps=args.maps,
    )  # fmt: skip
    print(markdown_table(report))
    print()
    print(comparison_table(report))
    for k, f in report["files"].items():
        print(f"{k}: {f}")
    if args.record:
        target = wdir if wdir is not None else DEFAULT_WEIGHTS.parent
        opts = [("--data", args.data), ("--out", args.out), ("--device", device), ("--samples", args.samples),
                ("--models", args.models), ("--split", args.split), ("--stride", args.stride),
                ("--max-windows", args.max_windows), ("--repeats", args.repeats), ("--weights-dir", args.weights_dir),
                ("--maps", args.maps)]
        cmd = "ado-warp eval-models " + " ".join(f"{k} {shlex.quote(str(v))}" for k, v in opts if v is not None) + " --record"
        print(f"recorded: {record_library(report, target, command=cmd)}")
        for c in write_model_cards(target, [m for m in models if m != "m1"]):
            print(f"card: {c}")
    return 0


def _build_kernels(args) -> int:
    import warp as wp

    from ado_warp.aot import build, parse_arch
    from ado_warp.models import REGISTRY

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    archs = [parse_arch(a) for a in args.arch]  # ValueError naming the value: exit 2
    models = [m.strip().lower() for m in args.models.split(",") if m.strip()]
    unknown = [m for m in models if m not in REGISTRY]
    if unknown or not models:
        raise ConfigError(f"--models {args.models!r}: known models are {sorted(REGISTRY)}")
    from ado_warp.semantics import DEFAULT_SEMANTICS, SemanticCalibration

    clusters = SemanticCalibration.load(args.semantics or DEFAULT_SEMANTICS).n_clusters  # bad file: named, exit 2
    out = Path(args.out)
    print(f"compiling the planner's Warp modules for {', '.join(f'sm_{a}' for a in sorted(set(archs)))} into {out} "
          f"(K = {load_config(args.config).mppi.samples}, models {','.join(models)}, {clusters} terrain clusters)")

    def progress(e):
        print(f"  {e['name']:<52} block {e['block_dim']:>3}  {e['compile_s']:6.2f} s  {e['bytes'] / 1024:7.1f} KiB  "
              f"({', '.join(e['models'])})", flush=True)

    try:
        m = build(archs, out, load_config(args.config), models, clusters=clusters, progress=progress)
    except RuntimeError as e:  # a module that does not compile (or no NVRTC): not bad input
        print(f"ado-warp: build-kernels failed: {e}", file=sys.stderr)
        return 1
    size = sum(e["bytes"] for e in m["modules"])
    print(f"{len(m['modules'])} modules, {size / 2**20:.2f} MiB, {m['total_s']:.1f} s (Warp {m['warp']}); "
          f"manifest: {out / 'manifest.json'}")
    print(f"use: ado-warp sim --kernels {out}   (or ADO_WARP_KERNELS={out})")
    return 0


def _seed_list(text: str) -> list[int]:
    """``--courses`` / ``--holdout``: comma-separated course seeds (integers >= 0), at least one, no repeats."""
    try:
        seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated course seeds, e.g. 1,2,3") from None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or more distinct course seeds >= 0, e.g. 1,2,3")
    return seeds


def _clusters_arg(text: str) -> int | str:
    """``--clusters``: K >= 1 or auto (the BIC minimum on the calibration courses)."""
    if text == "auto":
        return text
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a cluster count K >= 1 or auto")
    return k


def _k_range_arg(text: str) -> tuple[int, int]:
    """``--k-range``: LO-HI, 1 <= LO <= HI."""
    try:
        lo, hi = (int(t) for t in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO-HI, e.g. 2-10") from None
    if not 1 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 1 <= LO <= HI, e.g. 2-10")
    return lo, hi


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return v


def _calibrate_semantics(args) -> int:
    import shlex

    from ado_warp.calibrate_semantics import calibrate_semantics, make_encoder
    from ado_warp.config import replace_in
    from ado_warp.textures import texture_folder

    both = sorted(set(args.courses) & set(args.holdout))
    if both:
        raise ConfigError(f"--holdout {','.join(map(str, args.holdout))}: seeds {both} are also in --courses (held-out "
                          "courses must be others)")
    cfg = load_config(args.config)
    if args.texture_root is not None:
        try:
            texture_folder(args.texture_root)
        except ValueError as e:
            raise ConfigError(f"--texture-root {args.texture_root}: {e}") from None
        cfg = replace_in(cfg, "sim", texture_root=str(args.texture_root))
    try:
        encoder = make_encoder(args.encoder, patch=args.patch)
    except (FileNotFoundError, ValueError) as e:
        raise ConfigError(f"--encoder {args.encoder} / --patch {args.patch}: {e}") from None
    if args.patch > min(cfg.sim.camera_width, cfg.sim.camera_height):
        raise ConfigError(f"--patch {args.patch}: larger than the {cfg.sim.camera_width} x {cfg.sim.camera_height} px camera")
    out = Path(args.out) if args.out else Path("runs") / time.strftime("calibrate-%Y%m%d-%H%M%S")
    command = "ado-warp calibrate-semantics " + shlex.join(args.argv)
    result = calibrate_semantics(
        out, courses=args.courses, holdout=args.holdout, frames=args.frames, clusters=args.clusters,
        k_range=args.k_range, encoder=encoder, cfg=cfg, seed=args.seed, progress=not args.no_progress,
        command=command.rstrip(),
    )  # fmt: skip
    r = result.report
    evr = r["explained_variance_ratio"]
    print(f"encoder:            {r['encoder']['name']} {r['encoder']['settings']} (F = {r['encoder']['n_features']})")
    print(f"textures:           {r['textures']}")
    print(f"patches:            {r['patches']['calibration']} calibration (courses {r['calibration_courses']}), "
          f"{r['patches']['holdout']} held out (courses {r['holdout_courses']})")
    print(f"clusters K:         {r['n_clusters']} ({'BIC minimum' if r['clusters_chosen_by'] == 'bic' else 'given'}; "
          f"BIC minimum over K = {args.k_range[0]}..{args.k_range[1]} on the calibration courses: K = {r['bic_min_k']}"
          + (", the end of the range: no minimum inside it)" if r["bic_min_at_range_end"] else ")"))
    print(f"explained variance: {' + '.join(f'{v:.3f}' for v in evr)} = {r['explained_variance_total']:.3f}")
    print(f"held-out purity:    {r['purity_holdout']:.3f} (calibration courses {r['purity_calibration']:.3f})")
    print(f"wall time:          {r['wall_time_s']:.1f} s")
    for role, f in result.files.items():
        print(f"{role + ':':<20}{f}")
    print(f"results in {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ado-warp", description="Adaptive Dynamics Orchestration for MPPI, in NVIDIA Warp.",
                                epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"ado-warp {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sim", help="drive a course closed-loop in the MuJoCo world (default: the built-in course)",
                       epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--course", default=None, help="default | mixed | flat | ramp | a course .npz | a Verti-Bench world folder")
    s.add_argument("--seed", type=int, default=None, help="course seed (procedural courses)")
    s.add_argument("--device", default=None, help="cpu | cuda:0 (default: CUDA when present, else CPU)")
    s.add_argument("--samples", type=int, default=None, help="MPPI samples K (default 2000)")
    s.add_argument("--model", default="m1", help="dynamics model with --ado off (default m1)")
    s.add_argument("--ado", default="off", choices=["off", "reactive", "proactive"],
                   help="off: drive --model; reactive: choose among m1, m2, m3 every cycle; proactive: the same, "
                        "weighted by the terrain clusters ahead (colour camera, semantic map) (default off)")
    s.add_argument("--competence", default=None, metavar="FILE",
                   help="start from this competence file (a run's competence.json; --ado reactive|proactive)")
    s.add_argument("--semantics", default=None, metavar="FILE",
                   help="semantic calibration of --ado proactive (default: the shipped OpenCV-encoder one; "
                        "make one with ado-warp calibrate-semantics)")
    s.add_argument("--encoder", default=None, metavar="FILE.pt",
                   help="the torch encoder module of a calibration made with one (--ado proactive)")
    s.add_argument("--latency-profile", default=None, metavar="measured|orin_nx",
                   help="inference times for C and the loop latency: measured on this device or a platform profile "
                        "(default ado.latency_profile, measured)")
    s.add_argument("--no-latency", action="store_true",
                   help="apply each command at its cycle start (no compute latency in the loop)")
    s.add_argument("--config", default=None, help="TOML settings file ([vehicle], [map], [mppi], [sim])")
    s.add_argument("--max-time", type=float, default=None, help="give up after this much simulated time [s]")
    s.add_argument("--out", default=None, help="output folder (default: a new runs/sim-<time> folder)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--verbose", action="store_true", help="show Warp's module compile messages")
    s.add_argument("--kernels", default=None, metavar="DIR",
                   help="load the prebuilt CUDA kernels of ado-warp build-kernels from DIR before the first launch "
                        "(default: $ADO_WARP_KERNELS; CUDA only, ignored on the CPU)")
    s.add_argument("--pair", type=_pair_arg, default=None, metavar="N|all",
                   help="Verti-Bench start/goal pair (default 0), or all: each in turn into OUT/pair-N")
    s.add_argument("--vb-size", type=float, default=None, metavar="M", help="Verti-Bench world scaled to M x M m (default 8)")
    s.add_argument("--vb-relief", type=float, default=None, metavar="M", help="Verti-Bench relief scaled to <= M m (default 0.7)")
    s.set_defaults(func=_sim)

    m = sub.add_parser("models", help="list the model library (from the weights manifests and recorded evaluation)")
    m.add_argument("--weights-dir", default=None, help="weights folder (default: the shipped models/weights)")
    m.add_argument("--record-bench", default=None, metavar="FILE",
                   help="add the rollout latencies of a `pytest benchmarks --benchmark-json FILE` run to library.json and the cards")
    m.set_defaults(func=_models)

    e = sub.add_parser("eval-models", help="open-loop error per terrain group and rollout latency of every model (test split)")
    e.add_argument("--out", required=True, help="output folder of the table (md, csv, json) and plots (png)")
    e.add_argument("--data", default="data", help="data-set folder of scripts/gen_data.py (default: data)")
    e.add_argument("--device", default=None, help="cpu | cuda:0 (default: CUDA when present, else CPU)")
    e.add_argument("--samples", type=int, default=2000, help="K of the latency rollout (default 2000)")
    e.add_argument("--models", default="m1,m2,m3", help="comma-separated models (default m1,m2,m3)")
    e.add_argument("--split", default="test", choices=["train", "val", "test"], help="split to evaluate (default test)")
    e.add_argument("--stride", type=int, default=1, help="records between window starts (default 1: every window)")
    e.add_argument("--max-windows", type=int, default=None, help="evaluate at most this many windows (evenly spaced)")
    e.add_argument("--maps", default="course", choices=["course", "camera", "both"],
                   help="terrain of the replays: the course grid, the camera map of the window start, or both (default course)")
    e.add_argument("--repeats", type=int, default=7, help="timed latency rollouts per model, median reported (default 7)")
    e.add_argument("--weights-dir", default=None, help="evaluate the m2/m3 weights of this folder (default: the shipped ones)")
    e.add_argument("--record", action="store_true", help="write library.json and the model cards beside the weights evaluated")
    e.add_argument("--no-progress", action="store_true", help="no progress bars")
    e.add_argument("--verbose", action="store_true", help="show Warp's module compile messages")
    e.set_defaults(func=_eval_models)

    from ado_warp.calibrate_semantics import DEFAULT_COURSES, DEFAULT_FRAMES, DEFAULT_HOLDOUT, DEFAULT_K_RANGE

    c = sub.add_parser(
        "calibrate-semantics", epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="fit the semantic pipeline's PCA + mixture offline on RGB-D frames of procedural courses",
        description="Collect RGB-D frames at seeded random drivable poses on procedural mixed courses, encode them "
                    "into patch features, label each patch by the course class its centre ray hits, fit the PCA "
                    "(3 components) + Gaussian mixture (K) on the calibration courses and evaluate it on held-out "
                    "courses (purity, confusion, explained variance, BIC over K). Writes semantics.npz (load with "
                    "SemanticCalibration.load), report.json, report.md, pipeline.png (after the paper's Fig. 3) "
                    "and bic.png.",
    )  # fmt: skip
    c.add_argument("--clusters", type=_clusters_arg, default="auto", metavar="K|auto",
                   help="mixture components K, or auto: the BIC minimum over --k-range on the calibration courses "
                        "(default auto)")
    c.add_argument("--k-range", type=_k_range_arg, default=DEFAULT_K_RANGE, metavar="LO-HI",
                   help="K range of the BIC scan (default {}-{})".format(*DEFAULT_K_RANGE))
    c.add_argument("--frames", type=_positive_int, default=DEFAULT_FRAMES, metavar="N",
                   help=f"RGB-D frames per course (default {DEFAULT_FRAMES})")
    c.add_argument("--courses", type=_seed_list, default=list(DEFAULT_COURSES), metavar="SEEDS",
                   help="calibration mixed-course seeds, comma-separated (default {})".format(
                       ",".join(map(str, DEFAULT_COURSES))))
    c.add_argument("--holdout", type=_seed_list, default=list(DEFAULT_HOLDOUT), metavar="SEEDS",
                   help="held-out mixed-course seeds, none of --courses (default {}; 0 is the default course's "
                        "layout)".format(",".join(map(str, DEFAULT_HOLDOUT))))
    c.add_argument("--texture-root", default=None, metavar="DIR",
                   help="Verti-Bench data folder whose textures/ photos colour the ground (default: sim.texture_root, "
                        "procedural textures)")
    c.add_argument("--encoder", default="opencv", metavar="opencv|FILE.pt",
                   help="opencv (colour and texture statistics, default) or a torch module file (TorchScript or "
                        "torch.save; needs torch)")
    c.add_argument("--patch", type=_positive_int, default=8, metavar="P", help="patch side [px] (default 8)")
    c.add_argument("--seed", type=int, default=0, help="seed of the poses and the fits (default 0)")
    c.add_argument("--config", default=None, metavar="FILE.toml", help="settings file ([sim] camera, noise, textures)")
    c.add_argument("--out", default=None, help="output folder (default: a new runs/calibrate-<time> folder)")
    c.add_argument("--no-progress", action="store_true", help="no progress bars")
    c.set_defaults(func=_calibrate_semantics)

    k = sub.add_parser(
        "build-kernels", epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter,
        help="compile the planner's Warp modules ahead of time for CUDA architectures (no GPU needed)",
        description="Compile every Warp module the CUDA planner launches (M1, M2, M3 with the shipped weights, "
                    "the MPPI cycle, the terrain map, the history and competence kernels, proactive ADO's semantic "
                    "map and terrain context for the --semantics calibration) for each --arch with "
                    "NVRTC, into a folder laid out like Warp's kernel cache, plus manifest.json. Use it with "
                    "ado-warp sim --kernels DIR (or ADO_WARP_KERNELS=DIR) so the robot starts without JIT compiles.",
    )  # fmt: skip
    k.add_argument("--arch", action="append", required=True, metavar="sm_NN",
                   help="CUDA architecture, sm_87 (Jetson Orin) or 87, sm_90 (H100), ...; repeat for several")
    k.add_argument("--out", default="kernels-aot", metavar="DIR", help="output folder (default kernels-aot)")
    k.add_argument("--models", default="m1,m2,m3", help="comma-separated models (default m1,m2,m3)")
    k.add_argument("--config", default=None, metavar="FILE.toml", help="settings file (mppi.samples, horizon)")
    k.add_argument("--semantics", default=None, metavar="FILE",
                   help="semantic calibration whose cluster count proactive ADO's kernels are built for "
                        "(default: the shipped one, as ado-warp sim --ado proactive)")
    k.add_argument("--verbose", action="store_true", help="show Warp's module compile messages")
    k.set_defaults(func=_build_kernels)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[2:] if argv is None else argv[1:])
    try:
        return args.func(args)
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"ado-warp: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C outside a drive (start-up, model evaluation)
        print("ado-warp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

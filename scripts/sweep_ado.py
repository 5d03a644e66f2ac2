"""Sweep the ADO selection weights (alpha, beta, gamma) on a recorded drive (thin CLI over :mod:`ado_warp.sweep`).

Example (from the repository root)::

    ado-warp sim --course transition --model m1 --samples 256 --no-progress --out runs/sweep-run
    python scripts/sweep_ado.py --run runs/sweep-run/run.mcap --profile orin_nx --out runs/sweep

Replays the drive's commands through m1, m2 and m3 on the course's true terrain (``/terrain``),
then drives one orchestrator per grid point through the errors (the paper's Sec. VI-B) and
writes ``sweep.csv``, ``sweep.json`` and ``sweep_pareto.png`` into ``--out``; prints the Pareto
table and the knee, and where the defaults of ``[ado]`` lie. Exit codes: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _floats(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    if not vals:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least one number")
    return vals


def main(argv=None) -> int:
    from ado_warp.sweep import DEFAULT_GRID

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", required=True, nargs="+", help="run.mcap of one or more drives recorded by ado-warp sim "
                   "(several: every grid point is simulated on each and pooled over all decisions)")
    p.add_argument("--profile", default="orin_nx", help="latency profile of C (default orin_nx)")
    p.add_argument("--models", default="m1,m2,m3", help="model library, fallback first (default m1,m2,m3)")
    p.add_argument("--stride", type=int, default=1, help="records between window starts (default 1: every cycle)")
    p.add_argument("--alpha", type=_floats, default=DEFAULT_GRID["alpha"], help="alpha values [1/(m+rad)]")
    p.add_argument("--beta", type=_floats, default=DEFAULT_GRID["beta"], help="beta values [1/(m+rad)^2]")
    p.add_argument("--gamma", type=_floats, default=DEFAULT_GRID["gamma"], help="gamma values [1/ms]")
    p.add_argument("--margin", type=_floats, default=None, help="hysteresis switch_margin values (default: the run's)")
    p.add_argument("--eta", type=float, default=None, help="EMA learning rate (default: the run's ado.eta)")
    p.add_argument("--device", default="cpu", help="Warp device of the replay (default cpu)")
    p.add_argument("--out", default=None, help="output folder (default: beside the run, sweep/)")
    args = p.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import LATENCY_PROFILES
    from ado_warp.sweep import config_from_run, pareto_table, replay_errors, sweep, write_outputs

    runs = [Path(r) for r in args.run]
    for run in runs:
        if not run.is_file():
            print(f"sweep_ado: --run {run}: no such file", file=sys.stderr)
            return 2
    if args.profile not in LATENCY_PROFILES:
        print(f"sweep_ado: --profile {args.profile!r}: known: {sorted(LATENCY_PROFILES)}", file=sys.stderr)
        return 2
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    try:
        cfg = config_from_run(runs[0])
        tables = []
        for i, run in enumerate(runs):
            print(f"replaying {run} ({i + 1}/{len(runs)}) through {', '.join(models)}", flush=True)
            tables.append(replay_errors(run, None, models, device=args.device, stride=args.stride))
        prof = LATENCY_PROFILES[args.profile]
        missing = [m for m in models if m not in prof]
        if missing:
            raise ValueError(f"--profile {args.profile} has no latency for {missing}")
        C = {m: prof[m] for m in models}
        grid = {"alpha": args.alpha, "beta": args.beta, "gamma": args.gamma}
        if args.margin is not None:
            grid["switch_margin"] = args.margin
        result = sweep(tables, C, grid, eta=args.eta, ado=cfg.ado)
    except ValueError as e:
        print(f"sweep_ado: {e}", file=sys.stderr)
        return 2
    d = AdoConfig()
    defaults = {"alpha": d.alpha, "beta": d.beta, "gamma": d.gamma, "switch_margin": d.switch_margin}
    out = Path(args.out) if args.out else runs[0].parent / "sweep"
    settings = {"runs": [str(r) for r in runs], "profile": args.profile, "C_ms": C, "models": models, "stride": args.stride,
                "eta": args.eta if args.eta is not None else cfg.ado.eta, "window_steps": cfg.ado.window_steps,
                "inactive_rate_hz": cfg.ado.inactive_rate_hz, "windows": sum(len(t) for t in tables),
                "terrain": tables[0].terrain, "grid": grid}
    paths = write_outputs(result, out, settings=settings, defaults=defaults)
    rows = result["rows"]
    print(f"{len(runs)} drive(s), {settings['windows']} windows of {cfg.ado.window_steps} steps ({tables[0].terrain} terrain), "
          f"{rows[0]['scored'] if rows else 0} scored decisions, {len(rows)} grid points, profile {args.profile}")
    print(pareto_table(result, defaults))
    if result["knee"] is not None:
        k = rows[result["knee"]]
        print(f"knee: alpha {k['alpha']:g}, beta {k['beta']:g}, gamma {k['gamma']:g} /ms, margin {k['switch_margin']:g}: "
              f"e {k['e_mean']:.4f} m+rad, C {k['C_mean']:.2f} ms")
    print(f"defaults (AdoConfig): alpha {d.alpha:g}, beta {d.beta:g}, gamma {d.gamma:g} /ms, margin {d.switch_margin:g}")
    print("wrote " + ", ".join(str(v) for v in paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

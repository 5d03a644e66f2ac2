"""Command line: ``ado-warp sim`` (the main job)."""

from __future__ import annotations

import argparse
import sys

from ado_warp.config import ConfigError, load_config


def _sim(args) -> int:
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if args.verbose else wp.LOG_WARNING
    from ado_warp.models import REGISTRY
    from ado_warp.sim import run_sim, sim_config

    if args.model not in REGISTRY:
        raise ConfigError(f"--model {args.model!r}: known models are {sorted(REGISTRY)}")
    cfg = sim_config(load_config(args.config), samples=args.samples, seed=args.seed, course=args.course, max_time=args.max_time)
    result = run_sim(cfg, model=args.model, device=args.device, out_dir=args.out, progress=not args.no_progress)
    print(result.table())
    print(f"log:     {result.files['log']}  (open in Foxglove)")
    print(f"plot:    {result.files['plot']}")
    print(f"summary: {result.files['summary']}")
    print(f"results in {result.out_dir}")
    return 0 if result.reached_goal else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ado-warp", description="Adaptive Dynamics Orchestration for MPPI, in NVIDIA Warp.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sim", help="drive a course closed-loop in the MuJoCo world (default: the built-in course)")
    s.add_argument("--course", default=None, help="default | mixed | flat | ramp | a course .npz | a Verti-Bench world folder")
    s.add_argument("--seed", type=int, default=None, help="course seed (procedural courses)")
    s.add_argument("--device", default=None, help="cpu | cuda:0 (default: CUDA when present, else CPU)")
    s.add_argument("--samples", type=int, default=None, help="MPPI samples K (default 2000)")
    s.add_argument("--model", default="m1", help="dynamics model (default m1)")
    s.add_argument("--config", default=None, help="TOML settings file ([vehicle], [map], [mppi], [sim])")
    s.add_argument("--max-time", type=float, default=None, help="give up after this much simulated time [s]")
    s.add_argument("--out", default=None, help="output folder (default: a new runs/sim-<time> folder)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--verbose", action="store_true", help="show Warp's module compile messages")
    s.set_defaults(func=_sim)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"ado-warp: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

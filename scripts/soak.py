"""Soak the control cycle: many cycles per model with seeded random faults (thin CLI over :mod:`ado_warp.soak`).

Example (from the repository root)::

    python scripts/soak.py --model m1 --cycles 100000 --device cuda:0 --out runs/soak
    python scripts/soak.py --model all --cycles 2000 --device cpu --samples 64 --out runs/soak-cpu

Writes ``soak-<model>.json`` (the :class:`ado_warp.soak.SoakReport`) and ``soak-<model>.txt`` (its
table) into ``--out`` for each model and prints the tables. Exit codes: 0 no non-finite command
and no unexpected error in any model's soak, 1 otherwise, 2 bad input (option or device).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ado_warp.script_args import at_least, model_list, warp_device


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default="m1", help="m1, m2, m3, a comma-separated list, or all (default m1)")
    p.add_argument("--cycles", type=int, default=100_000, help="cycles per model (default 100000)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    p.add_argument("--samples", type=int, default=None, help="K, MPPI samples (default mppi.samples, 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the course, the robot and the faults (default 0)")
    p.add_argument("--fault-rate", type=float, default=0.05, help="probability of a fault per cycle (default 0.05)")
    p.add_argument("--out", default="runs/soak", help="output folder (default runs/soak)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    names = model_list(p, "--model", args.model)
    at_least(p, "--cycles", args.cycles, 1)
    if args.samples is not None:
        at_least(p, "--samples", args.samples, 2)
    if not 0.0 <= args.fault_rate <= 1.0:
        p.error(f"--fault-rate {args.fault_rate}: expected a probability in [0, 1]")

    from ado_warp.soak import soak

    device = warp_device("soak.py", args.device)
    if device is None:
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ok = True
    for name in names:
        try:
            rep = soak(name, args.cycles, device=device, samples=args.samples, seed=args.seed,
                       fault_rate=args.fault_rate, progress=not args.no_progress)
        except ValueError as e:  # a setting out of range (e.g. --samples in the config's checks)
            print(f"soak.py: {e}", file=sys.stderr)
            return 2
        (out / f"soak-{name}.json").write_text(rep.to_json() + "\n")
        table = rep.table()
        (out / f"soak-{name}.txt").write_text(table + "\n")
        print(table + "\n")
        ok &= rep.ok
    print(f"reports in {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

"""Cycle latency against K and H per model (thin CLI over :func:`ado_warp.scaling.measure`).

Example (from the repository root)::

    python scripts/scaling.py --models m1,m2,m3 --k 250,500,1000,2000,4000,8000,16000 --h 10,20,30,50,100 \\
        --device cuda:0 --repeats 20 --out runs/scaling
    python scripts/scaling.py --models m1 --k 16,32 --h 5,10 --k-fixed 16 --h-fixed 5 --device cpu --repeats 3 \\
        --out runs/scaling-cpu

The K sweep runs every ``--k`` at H = ``--h-fixed`` (default 30), the H sweep every ``--h`` at
K = ``--k-fixed`` (default 2000); with M1 among the models the point MPPI-Generic publishes
(K = 2048, H = 100; their RTX 4090 figure 0.146 ms) is added unless ``--no-mppi-generic``. Horizons
past 35 get a larger map (the smallest that covers the rollouts' reach, see
:mod:`ado_warp.scaling`). Writes ``<out>/scaling.md`` (the table), ``<out>/scaling.json`` (meta and
rows) and ``<out>/scaling.png`` (two log-log panels) and prints the table; one progress line per
point on stderr. Exit codes: 0 done, 2 bad input (option or device).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ado_warp.script_args import at_least, model_list, warp_device
K_GRID = "250,500,1000,2000,4000,8000,16000"
H_GRID = "10,20,30,50,100"


def _int_list(p: argparse.ArgumentParser, option: str, text: str, lo: int) -> list[int]:
    """A comma-separated list of integers >= lo, or a parser error naming the option."""
    items = [t.strip() for t in text.split(",")]
    try:
        values = [int(t) for t in items]
    except ValueError:
        p.error(f"{option} {text!r}: expected a comma-separated list of integers")
    if not values or any(v < lo for v in values):
        p.error(f"{option} {text!r}: every value must be at least {lo}")
    return values


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", default="m1,m2,m3", help="comma-separated m1, m2, m3, or all (default m1,m2,m3)")
    p.add_argument("--k", default=K_GRID, help=f"K of the K sweep, comma-separated (default {K_GRID})")
    p.add_argument("--h", default=H_GRID, help=f"H of the H sweep, comma-separated (default {H_GRID})")
    p.add_argument("--k-fixed", type=int, default=2000, help="K of the H sweep (default 2000)")
    p.add_argument("--h-fixed", type=int, default=30, help="H of the K sweep (default 30)")
    p.add_argument("--no-mppi-generic", action="store_true", help="leave out M1's K = 2048, H = 100 point")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    p.add_argument("--repeats", type=int, default=20, help="timed cycles per point (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed cycles per point first (default 3)")
    p.add_argument("--out", default="runs/scaling", help="output folder (default runs/scaling)")
    args = p.parse_args(argv)
    names = model_list(p, "--models", args.models)
    ks = _int_list(p, "--k", args.k, 2)
    hs = _int_list(p, "--h", args.h, 1)
    at_least(p, "--k-fixed", args.k_fixed, 2, "the nominal and a stop")
    at_least(p, "--h-fixed", args.h_fixed, 1)
    at_least(p, "--repeats", args.repeats, 1)
    at_least(p, "--warmup", args.warmup, 0)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from ado_warp import scaling
    from ado_warp.provenance import device_info

    device = warp_device("scaling.py", args.device)
    if device is None:
        return 2
    points = scaling.grid(names, ks, hs, k_fixed=args.k_fixed, h_fixed=args.h_fixed, mppi_generic=not args.no_mppi_generic)
    print(f"scaling.py: {len(points)} points on {device}, {args.repeats} timed cycles each", file=sys.stderr, flush=True)
    try:
        rows = scaling.measure(names, ks, hs, device, args.repeats, args.warmup, k_fixed=args.k_fixed,
                               h_fixed=args.h_fixed, mppi_generic=not args.no_mppi_generic)  # fmt: skip
    except ValueError as e:  # a setting the config refuses (e.g. a map too large for a horizon)
        print(f"scaling.py: {e}", file=sys.stderr)
        return 2
    meta = device_info(device) | {"repeats": args.repeats, "warmup": args.warmup, "k_fixed": args.k_fixed,
                                          "h_fixed": args.h_fixed}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = scaling.table(rows, meta)
    (out / "scaling.md").write_text(text)
    (out / "scaling.json").write_text(scaling.to_json(rows, meta) + "\n")
    scaling.plot(rows, out / "scaling.png", meta)
    print(text, flush=True)
    print(f"scaling.py: wrote {out / 'scaling.md'}, {out / 'scaling.json'} and {out / 'scaling.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

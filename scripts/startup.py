"""Start-up time of the planner, cold, warm and with prebuilt kernels (thin CLI over :mod:`ado_warp.startup`).

Example (from the repository root)::

    python scripts/startup.py --device cuda:0 --out runs/startup
    python scripts/startup.py --device cuda:0 --kernels kernels-aot      # a folder of ado-warp build-kernels
    python scripts/startup.py --device cpu --modes cold,warm --models m1 --samples 64

Each start is a new process: ``cold`` with an empty Warp kernel cache (everything JIT-compiled),
``warm`` with the cache ``cold`` filled, ``prebuilt`` (CUDA) with an empty cache and the modules of
a ``build-kernels`` folder (``--kernels``; default: one built for this device's arch first, untimed).
Writes ``<out>/startup.md`` and ``<out>/startup.json`` and prints the table. Exit codes: 0 done,
2 bad input (option or device), 1 a start failed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ado_warp.script_args import at_least, model_list, warp_device


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", default="all", help="m1, m2, m3, a comma-separated list, or all (default all)")
    p.add_argument("--samples", type=int, default=2000, help="K, MPPI samples (default 2000)")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: Warp's default)")
    p.add_argument("--modes", default=None,
                   help="comma-separated cold, warm, prebuilt (default: all three on CUDA, cold and warm on the CPU)")
    p.add_argument("--kernels", default=None, metavar="DIR", help="build-kernels folder for prebuilt (default: built now)")
    p.add_argument("--out", default="runs/startup", help="output folder (default runs/startup)")
    args = p.parse_args(argv)
    names = model_list(p, "--models", args.models)
    at_least(p, "--samples", args.samples, 2, "the nominal and a stop")
    if args.kernels is not None and not Path(args.kernels).is_dir():
        p.error(f"--kernels {args.kernels}: no such folder (make one with ado-warp build-kernels)")

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    from ado_warp import startup
    from ado_warp.provenance import device_info

    device = warp_device("startup.py", args.device)
    if device is None:
        return 2
    cuda = device.startswith("cuda")
    modes = startup.MODES if cuda else ("cold", "warm")
    if args.modes is not None:
        modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
        if not modes or any(m not in startup.MODES for m in modes):
            p.error(f"--modes {args.modes!r}: expected a comma-separated list of {', '.join(startup.MODES)}")
        if "prebuilt" in modes and not cuda:
            p.error(f"--modes {args.modes!r}: prebuilt needs a CUDA --device (got {device})")
    try:
        rows = startup.measure(device, names, args.samples, modes=modes, kernels=args.kernels,
                               progress=lambda s: print(s, file=sys.stderr, flush=True))  # fmt: skip
    except RuntimeError as e:
        print(f"startup.py: {e}", file=sys.stderr)
        return 1
    meta = device_info(device) | {"samples": args.samples, "models": list(names)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = startup.table(rows, names, meta)
    (out / "startup.md").write_text(text)
    (out / "startup.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    print(text, flush=True)
    print(f"startup.py: wrote {out / 'startup.md'} and {out / 'startup.json'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

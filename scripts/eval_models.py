"""Evaluate the model library on the test split (thin CLI over :mod:`ado_warp.evaluation`).

Examples (from the repository root)::

    python scripts/eval_models.py --data data --out runs/eval            # table + plots
    python scripts/eval_models.py --data data --out runs/eval --record   # also the cards

Per model (M1, M2, M3 on the Warp runtime path) and terrain group: the paper's discounted
open-loop error e over 30-step windows (mean and variance), and the latency of one K x 30
rollout. Writes ``eval.md``, ``eval.csv``, ``eval.json``, ``eval_errors.png`` and
``eval_pareto.png`` into ``--out``; ``--record`` also writes ``library.json`` and the model cards
beside the weights evaluated. Same as ``ado-warp eval-models``. On a 2-core CPU the 8,885 test
windows (batched per course) and the latency runs take about 30 s.
"""

from __future__ import annotations

import sys

from ado_warp.cli import main as cli_main

if __name__ == "__main__":
    sys.exit(cli_main(["eval-models", *sys.argv[1:]]))

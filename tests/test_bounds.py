"""The kernels whose CPU thread blocks run at their CUDA width, again with every array access checked.

A thread of a block that reads past its array computes nothing wrong that a result check would see
when the value is not used (the M1 rollout's threads without steps once read the controls past the
horizon), but on CUDA it reads another allocation or faults. Warp's debug mode bounds-checks every
access (an out-of-range index aborts the process), so this runs the ``wide_cpu_blocks`` tests once
more in a pytest of its own in that mode (``tests/conftest.py``: ``ADO_WARP_TEST_BOUNDS``).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import BOUNDS_ENV, BOUNDS_RUN

TESTS = Path(__file__).resolve().parent


@pytest.mark.skipif(BOUNDS_RUN, reason="inside the bounds-checked run itself")
def test_block_kernels_stay_inside_their_arrays():
    env = dict(os.environ, **{BOUNDS_ENV: "1"})
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(TESTS)],
                          capture_output=True, text=True, env=env, cwd=TESTS.parent)
    out = done.stdout + done.stderr
    # an out-of-range access traps (a fatal error with the test's frame in the traceback) or asserts
    marks = ("Assertion failed", "Fatal Python error", "tests/test_")
    checks = [ln for ln in out.splitlines() if any(m in ln for m in marks) or ln.startswith(("FAILED", "ERROR"))]
    why = "\n".join(checks[:20]) + "\n...\n" + out[-1500:]
    assert done.returncode == 0, why
    assert " passed" in done.stdout and "failed" not in done.stdout, why

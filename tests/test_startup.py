"""Start-up timing (ado_warp.startup, scripts/startup.py): each start a new process with its own kernel cache."""

import json
import math
from pathlib import Path

import pytest

from ado_warp import startup
from script_loader import load_script

ROOT = Path(__file__).resolve().parents[1]


def _cli():
    return load_script("scripts/startup.py")


def test_cold_compiles_into_its_empty_cache_and_warm_reuses_it(tmp_path):
    said = []
    rows = startup.measure("cpu", ("m1",), 16, modes=("cold", "warm"), workdir=tmp_path, progress=said.append)
    cold, warm = rows
    assert (cold["mode"], warm["mode"]) == ("cold", "warm") and said == ["start-up: cold", "start-up: warm"]
    assert cold["compiled"] > 0  # the new cache was empty: every module of the cycle compiled
    assert warm["compiled"] == 0  # the same cache: nothing compiled again
    for r in rows:
        cmd = r["m1"]["command"]
        assert len(cmd) == 2 and all(math.isfinite(v) for v in cmd)
        assert 0 < r["import_s"] < r["total_s"] and r["m1"]["first_step_s"] > 0
    assert cold["m1"]["command"] == warm["m1"]["command"]  # same seed, same start: the same first command
    assert not any(tmp_path.iterdir())  # the caches were temporary


def test_warm_alone_fills_a_cache_first(tmp_path):
    said = []
    (row,) = startup.measure("cpu", ("m1",), 16, modes=("warm",), workdir=tmp_path, progress=said.append)
    assert said == ["start-up: filling a cache for warm (untimed)", "start-up: warm"]
    assert row["compiled"] == 0


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"modes": ("hot",)}, "modes ['hot']"),
    ({"modes": ("prebuilt",)}, "device = cpu: prebuilt kernels are CUDA binaries"),
])
def test_measure_refuses_bad_modes(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        startup.measure("cpu", ("m1",), 16, **kwargs)


def test_the_cli_writes_the_table_and_json(tmp_path, capsys):
    out = tmp_path / "out"
    assert _cli().main(["--device", "cpu", "--models", "m1", "--samples", "16", "--modes", "warm", "--out", str(out)]) == 0
    text = (out / "startup.md").read_text()
    assert "| warm |" in text and text in capsys.readouterr().out
    data = json.loads((out / "startup.json").read_text())
    assert data["meta"]["device"] == "cpu" and [r["mode"] for r in data["rows"]] == ["warm"]


@pytest.mark.parametrize(("args", "message"), [
    (["--models", "m9"], "--models 'm9'"),
    (["--samples", "1"], "--samples 1"),
    (["--modes", "cold,hot"], "--modes 'cold,hot'"),
    (["--modes", "prebuilt"], "prebuilt needs a CUDA --device"),
    (["--kernels", "no-such-folder"], "--kernels no-such-folder: no such folder"),
    (["--device", "cuda:99"], "--device 'cuda:99'"),
])
def test_the_cli_refuses_bad_options_with_exit_code_2(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    try:
        rc = _cli().main(["--device", "cpu", "--models", "m1", "--out", str(out), *args])
    except SystemExit as e:  # argparse's p.error
        rc = e.code
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()

"""Imports run downwards (ARCHITECTURE.md, layers): checked in a fresh interpreter's ``sys.modules``."""

import json
import subprocess
import sys

import pytest


def _loaded(*modules: str) -> set[str]:
    """The ado_warp modules a fresh interpreter holds after importing ``modules``."""
    code = (
        "import importlib, json, sys\n"
        f"for m in {list(modules)!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('ado_warp'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_training_and_the_data_readers_do_not_reach_the_planner_or_the_simulator():
    pytest.importorskip("torch")
    mods = _loaded("ado_warp.models.train", "ado_warp.models.train.train", "ado_warp.data_io")
    assert "ado_warp.data_io" in mods and "ado_warp.models.train.train" in mods
    for m in mods:
        # train.py reads the data set only through the readers (its loaders import them when called)
        assert m not in ("ado_warp.planner", "ado_warp.sim", "ado_warp.world", "ado_warp.stack", "ado_warp.dataset",
                         "ado_warp.dataset_plan"), m


def test_readers_replay_and_metrics_stay_below_the_planner_and_the_simulator():
    mods = _loaded("ado_warp.data_io", "ado_warp.replay", "ado_warp.metrics")
    assert not mods & {"ado_warp.planner", "ado_warp.sim", "ado_warp.world", "ado_warp.stack", "ado_warp.dataset",
                       "ado_warp.dataset_plan", "ado_warp.evaluation", "ado_warp.report", "ado_warp.model_cards"}, sorted(mods)


def test_the_statistics_load_without_the_report_and_the_cards_above_them():
    # evaluation.py (statistics) sits below report.py (tables, plots) and model_cards.py (library
    # record, cards); only evaluate_models(out_dir=...) reaches report.write_outputs, when called
    mods = _loaded("ado_warp.evaluation")
    assert not mods & {"ado_warp.report", "ado_warp.model_cards", "ado_warp.plot"}, sorted(mods)
    assert "ado_warp.model_cards" not in _loaded("ado_warp.report")


def test_data_readers_import_only_plain_data_and_the_log_reader():
    mods = _loaded("ado_warp.data_io")
    assert mods <= {"ado_warp", "ado_warp.data_io", "ado_warp.state", "ado_warp.terrain_classes", "ado_warp.mcap_log",
                    "ado_warp.mcap_reader", "ado_warp.mcap_schemas"}, sorted(mods)


def test_the_log_reader_and_the_schemas_sit_below_the_writer():
    # mcap_schemas (wire format) <- mcap_reader (readers) <- mcap_log (RunLogger, re-exports the readers)
    assert _loaded("ado_warp.mcap_reader") <= {"ado_warp", "ado_warp.mcap_reader", "ado_warp.mcap_schemas", "ado_warp.state"}
    assert "ado_warp.mcap_log" not in _imports_anywhere("ado_warp.mcap_reader")
    assert not _imports_anywhere("ado_warp.mcap_schemas") & {"ado_warp.mcap_log", "ado_warp.mcap_reader"}
    # only the writer's command schema reaches the kernels (for the critic names), inside a function
    assert "ado_warp.kernels.mppi" not in _loaded("ado_warp.mcap_log")


SIMULATED_WORLD = {"ado_warp.world", "ado_warp.camera", "ado_warp.sim", "ado_warp.courses", "ado_warp.terrain_courses",
                   "ado_warp.relief", "ado_warp.routes", "ado_warp.verti_bench", "ado_warp.dataset", "ado_warp.dataset_plan"}


def test_the_stack_never_imports_the_world():
    mods = _loaded("ado_warp.stack")
    assert "ado_warp.planner" in mods
    assert not mods & SIMULATED_WORLD, sorted(mods)


def test_route_search_and_the_loader_sit_below_the_course_generators():
    # routes.py <- verti_bench.py <- courses.py (which re-exports their public names), never upwards
    assert not _imports_anywhere("ado_warp.routes") & {"ado_warp.courses", "ado_warp.verti_bench"}
    assert "ado_warp.courses" not in _imports_anywhere("ado_warp.verti_bench")
    mods = _loaded("ado_warp.courses")
    assert {"ado_warp.routes", "ado_warp.verti_bench"} <= mods
    assert not mods & {"ado_warp.planner", "ado_warp.stack", "ado_warp.models", "ado_warp.sim", "ado_warp.world"}, sorted(mods)


def _imports_anywhere(module: str) -> set[str]:
    """Every ``ado_warp`` module that ``module``'s source imports, at its top or inside a function
    (lazy imports count: they are the same dependency)."""
    import ast
    import importlib.util

    tree = ast.parse(open(importlib.util.find_spec(module).origin).read())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in out if m.startswith("ado_warp")}


ABOVE_THE_READERS = {"ado_warp.dataset", "ado_warp.dataset_plan", "ado_warp.planner", "ado_warp.sim", "ado_warp.world",
                     "ado_warp.stack", "ado_warp.evaluation", "ado_warp.report", "ado_warp.model_cards"}


@pytest.mark.parametrize("module", ["ado_warp.models.train.train", "ado_warp.models.train.data",
                                    "ado_warp.models.train.settings", "ado_warp.models.train.nets", "ado_warp.data_io",
                                    "ado_warp.replay", "ado_warp.metrics", "ado_warp.mcap_reader", "ado_warp.mcap_schemas"])
def test_no_lazy_import_reaches_up(module):
    """Also the imports inside functions (``load_split``, ``windows`` of the training loaders)."""
    pytest.importorskip("torch")
    assert not _imports_anywhere(module) & ABOVE_THE_READERS, sorted(_imports_anywhere(module) & ABOVE_THE_READERS)


def test_the_data_generator_and_the_stack_do_not_import_the_simulator_driver():
    assert "ado_warp.sim" not in _imports_anywhere("ado_warp.dataset")
    # the plan (courses, splits, runs) sits below the generator and drives nothing
    assert not _imports_anywhere("ado_warp.dataset_plan") & {"ado_warp.dataset", "ado_warp.sim", "ado_warp.stack",
                                                            "ado_warp.world", "ado_warp.planner", "ado_warp.models"}
    assert not _imports_anywhere("ado_warp.stack") & SIMULATED_WORLD


def test_the_training_data_and_settings_sit_below_the_stages():
    # settings <- data (mosaics, windows) <- train (losses, stages; re-exports both)
    pytest.importorskip("torch")
    assert not _imports_anywhere("ado_warp.models.train.settings")
    assert "ado_warp.models.train.train" not in _imports_anywhere("ado_warp.models.train.data")

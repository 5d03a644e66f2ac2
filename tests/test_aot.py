"""Ahead-of-time kernels: ``ado-warp build-kernels`` compiles exactly the modules a CUDA planner
launches, and ``use_prebuilt`` loads them so that the planner compiles nothing."""

import json
import os
import subprocess
import sys
import textwrap

import pytest
import warp as wp

from ado_warp import aot
from ado_warp.cli import main
from ado_warp.kernels import bicycle, competence, mppi, terrain, weights
from ado_warp.kernels import proactive, semantics
from ado_warp.models import m2, m3
from ado_warp.semantics import DEFAULT_SEMANTICS, SemanticCalibration

ARCH = 87  # Jetson Orin: the robot's GPU
K_SHIPPED = SemanticCalibration.load(DEFAULT_SEMANTICS).n_clusters  # what build-kernels builds proactive ADO for


def _nvrtc_or_skip():
    wp.init()
    if wp.get_cuda_toolkit_version() is None:
        pytest.skip("this Warp build has no NVRTC: ahead-of-time CUDA compilation is not available")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The CLI run in a fresh interpreter: sm_87 kernels of the default configuration, and its manifest."""
    _nvrtc_or_skip()
    out = tmp_path_factory.mktemp("kernels")
    argv = [sys.executable, "-m", "ado_warp", "build-kernels", "--arch", f"sm_{ARCH}", "--out", str(out)]
    done = subprocess.run(argv, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return out, json.loads((out / aot.MANIFEST).read_text()), done.stdout


def _expected():
    """(module, CUDA block size) of every launch of a CUDA planner, from the models' own documented
    choices (AUTO_IMPL["cuda"], the factories, the block constants), not from the recorder."""
    want = {(mppi.sample_controls_kernel.module, mppi.SAMPLE_BLOCK), (weights.softmax_weights_kernel.module, weights.REDUCE_BLOCK),
            (bicycle.m1_rollout_kernel.module, bicycle.M1_BLOCK),
            (mppi.critics_kernel.module, mppi.CRITIC_BLOCK)}
    assert m2.AUTO_IMPL["cuda"] == "fused-warp" and m3.AUTO_IMPL["cuda"] == "fused"
    want.add((m2.m2_warp_kernel(m2.HIDDEN, m2.ACTIVATION, m2.WARP_THREADS // m2.WARP_SAMPLES).module, m2.WARP_THREADS))
    want.add((m3.m3_fused_kernel(m3.FUSED_SAMPLES, m3.FUSED_BLOCK // m3.FUSED_SAMPLES).module, m3.FUSED_BLOCK))
    for mod in (terrain, competence):
        want.add((wp.get_module(mod.__name__), 256))
    want.add((wp.get_module("ado_warp.history"), 256))
    return want


def test_planner_modules_are_what_a_cuda_planner_launches():
    mods = aot.planner_modules()
    got = {(p.module, p.block_dim) for p in mods}
    assert got == _expected()
    # 4 (the weights and update, the sampler, the critics, bicycle) + 1 (M2's warp kernel) + 1 (M3's fused kernel) + 3 (stack)
    assert len(mods) == 9
    by_name = {p.name: p for p in mods}
    assert by_name["ado_warp.kernels.weights"].models == ["m1", "m2", "m3"]
    assert set(by_name["ado_warp.kernels.weights"].kernels) == {
        "softmax_weights_kernel", "update_nominal_kernel"}
    # modules of functions only (layout, the nn factories' own module) have nothing to compile: never listed
    assert "ado_warp.kernels.layout" not in by_name and "ado_warp.kernels.nn" not in by_name
    # M2's layer-by-layer kernels and M3's (their own modules) are not launched on CUDA, so not built
    assert "ado_warp.models.m2" not in by_name and "ado_warp.models.m3" not in by_name
    assert [p.name for p in aot.planner_modules(models=("m1",), stack=False)] == [
        mppi.sample_controls_kernel.module.name, "ado_warp.kernels.bicycle", mppi.critics_kernel.module.name, "ado_warp.kernels.weights"]
    with pytest.raises(ValueError, match="m9"):
        aot.planner_modules(models=("m9",))
    # proactive ADO: the semantic map's module and the terrain-context kernel of that cluster count
    got = {(p.module, p.block_dim) for p in aot.planner_modules(clusters=7)}
    assert got == _expected() | {(wp.get_module(semantics.__name__), 256),
                                 (proactive.context_kernels(7).sums.module, proactive.SUMS_BLOCK),
                                 (proactive.context_kernels(7).combine.module, proactive.COMBINE_BLOCK)}
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="clusters"):
            aot.planner_modules(clusters=bad)


def test_build_writes_every_module_with_the_live_hash(built):
    out, manifest, stdout = built
    assert manifest["warp"] == wp.__version__ and manifest["archs"] == [ARCH]
    assert manifest["config"] == {"samples": 2000, "horizon": 30, "models": ["m1", "m2", "m3"], "stack": True,
                                  "clusters": K_SHIPPED}
    assert set(manifest["provenance"]) >= {"ado_warp", "git_commit", "warp"}
    # hashes computed in this interpreter equal those of the build's: the artifacts are found by name
    live = {(p.identifier(), p.block_dim): p.hash() for p in aot.planner_modules(clusters=K_SHIPPED)}
    listed = {(m["identifier"], m["block_dim"]): m["hash"] for m in manifest["modules"]}
    assert listed == live
    for m in manifest["modules"]:
        folder = out / m["identifier"]
        (binary,) = m["artifacts"][str(ARCH)]
        assert binary == f"{m['identifier']}.sm{ARCH}.cubin" and (folder / binary).stat().st_size > 0
        assert (folder / f"{m['identifier']}.meta").is_file()
        assert m["bytes"] == sum(f.stat().st_size for f in folder.iterdir())
        assert m["compile_s"] > 0
        assert m["name"] in stdout
    assert "12 modules" in stdout and f"{K_SHIPPED} terrain clusters" in stdout


def test_match_manifest_falls_back_with_named_reasons(built, tmp_path):
    out, manifest, _ = built
    mods = aot.planner_modules()
    todo, rep = aot.match_manifest(out, mods, ARCH)
    assert [p for p, _ in todo] == mods and not rep.missing and not rep.warnings
    todo, rep = aot.match_manifest(out, mods, 90)  # not built for sm_90
    assert not todo and len(rep.missing) == len(mods) and "sm_90" in rep.warnings[0]

    def variant(edit):
        d = tmp_path / f"v{len(list(tmp_path.iterdir()))}"
        d.mkdir()
        m = json.loads(json.dumps(manifest))
        edit(m)
        (d / aot.MANIFEST).write_text(json.dumps(m))
        return aot.match_manifest(d, mods, ARCH)

    todo, rep = variant(lambda m: m.update(warp="0.0.1"))
    assert not todo and "built with Warp 0.0.1" in rep.warnings[0]
    todo, rep = variant(lambda m: m.update(cuda_toolkit="12.6"))
    assert not todo and "CUDA toolkit 12.6" in rep.warnings[0]

    def stale_m2(m):  # M2's warp kernel built from other source: another hash
        e = next(e for e in m["modules"] if e["name"].startswith("m2_warp"))
        e["identifier"] = e["identifier"][:-7] + "0000000"

    todo, rep = variant(stale_m2)
    assert len(todo) == len(mods) - 1
    ((name, reason),) = rep.missing
    assert name.startswith("m2_warp") and "module hash changed" in reason and name in rep.warnings[0]
    todo, rep = aot.match_manifest(tmp_path / "nowhere", mods, ARCH)
    assert not todo and "no readable manifest" in rep.warnings[0]


def test_use_prebuilt_refuses_the_cpu(tmp_path):
    with pytest.raises(ValueError, match="device = cpu"):
        aot.use_prebuilt(tmp_path, "cpu")


@pytest.mark.parametrize("text, arch", [("sm_87", 87), ("87", 87), ("SM90", 90), (" sm_100 ", 100), (75, 75)])
def test_parse_arch(text, arch):
    assert aot.parse_arch(text) == arch


@pytest.mark.parametrize("text", ["sm_8x", "", "ampere", "sm_30", "8.7"])
def test_parse_arch_rejects(text):
    with pytest.raises(ValueError, match="--arch"):
        aot.parse_arch(text)


def test_cli_exit_codes(tmp_path, capsys, monkeypatch):
    assert main(["build-kernels", "--arch", "sm_8x", "--out", str(tmp_path / "k")]) == 2
    assert "'sm_8x'" in capsys.readouterr().err
    assert main(["build-kernels", "--arch", "87", "--models", "m1,m9", "--out", str(tmp_path / "k")]) == 2
    assert "m1,m9" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()
    with pytest.raises(SystemExit) as info:  # --arch is required: argparse's usage error
        main(["build-kernels"])
    assert info.value.code == 2
    assert main(["build-kernels", "--arch", "87", "--semantics", str(tmp_path / "none.npz"), "--out", str(tmp_path / "k")]) == 2
    assert "none.npz" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()
    assert main(["sim", "--kernels", str(tmp_path / "none")]) == 2
    assert "--kernels" in capsys.readouterr().err
    monkeypatch.setenv(aot.ENV_VAR, str(tmp_path / "gone"))
    assert main(["sim"]) == 2
    assert aot.ENV_VAR in capsys.readouterr().err


_NO_COMPILE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import warp as wp
    from warp._src import context

    compiled = []
    real = context.Module._compile
    def spy(self, *a, **k):
        compiled.append(self.name)
        return real(self, *a, **k)
    context.Module._compile = spy

    from ado_warp import aot
    from ado_warp.config import Config
    from ado_warp.models import make_model
    from ado_warp.context import TerrainContext
    from ado_warp.history import History
    from ado_warp.planner import MPPIPlanner
    from ado_warp.terrain import TerrainMap

    k = int(sys.argv[2])
    rep = aot.use_prebuilt(sys.argv[1], "cuda:0", clusters=k)
    names = {p.name for p in aot.planner_modules(clusters=k)}
    cfg = Config()
    tmap = TerrainMap(cfg.map, cfg.vehicle, centre=np.zeros(2), n_clusters=k, device="cuda:0")
    cmds = {}
    for name in ("m1", "m2", "m3"):
        planner = MPPIPlanner(cfg, make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device="cuda:0"), tmap)
        planner.set_path([[0.0, 0.0], [5.0, 0.0]])
        cmds[name] = planner.step(np.zeros(9)).command.tolist()
    TerrainContext(tmap, History(8, xi_dim=k, device="cuda:0"), lam=0.9).update(planner)  # proactive's kernel
    wp.synchronize()
    print(json.dumps({"loaded": rep.loaded, "missing": rep.missing, "compiled": sorted(set(compiled) & names),
                      "commands": cmds}))
    """
)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA GPU")
def test_prebuilt_kernels_load_without_compiling(tmp_path):
    arch = wp.get_device("cuda:0").arch
    out = tmp_path / "kernels"
    manifest = aot.build([arch], out, clusters=K_SHIPPED)
    cache = tmp_path / "cache"
    cache.mkdir()
    env = dict(os.environ, WARP_CACHE_PATH=str(cache))
    done = subprocess.run([sys.executable, "-c", _NO_COMPILE, str(out), str(K_SHIPPED)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    res = json.loads(done.stdout.strip().splitlines()[-1])
    assert not res["missing"] and len(res["loaded"]) == len(manifest["modules"])
    assert res["compiled"] == []  # no planner module went through Warp's compile step
    idents = {m["identifier"] for m in manifest["modules"]}
    assert not idents & {p.name for p in cache.rglob("*")}  # nor did any land in the empty cache
    assert all(len(c) == 2 and all(abs(v) < 10 for v in c) for c in res["commands"].values())

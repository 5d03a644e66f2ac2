"""The model interface shared by the library: per-sample start states and the x0 contract."""

import numpy as np
import pytest
import warp as wp

from ado_warp.config import VehicleConfig
from ado_warp.models import make_model
from ado_warp.models.m2 import IMPLS as M2_IMPLS
from ado_warp.models.m2 import random_m2_arrays
from ado_warp.models.m3 import IMPLS as M3_IMPLS
from ado_warp.models.m3 import random_m3_arrays
from ado_warp.state import NX, VX, WZ, X, Y, YAW
from rollout_helpers import random_controls, random_terrain, start_state, warp_rollout

VEH = VehicleConfig()
DT = 0.15
RANDOM = {"m2": random_m2_arrays, "m3": random_m3_arrays}


def model(name, device, rng, impl="auto"):
    opts = {"weights": RANDOM[name](rng, scale=1.5)} if name in RANDOM else {}
    if impl != "auto":
        opts["impl"] = impl
    return make_model(name, VEH, dt=DT, device=device, **opts)


@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_one_start_state_per_sample_matches_separate_rollouts(device, rng, name):
    terrain = random_terrain(rng, device)
    m = model(name, device, rng)
    k, h = 5, 7
    controls = random_controls(rng, k, h)
    x0 = np.tile(start_state(), (k, 1))
    x0[:, [X, Y]] += rng.uniform(-1.0, 1.0, (k, 2))  # some start over the unknown patch
    x0[:, YAW] += rng.uniform(-2.0, 2.0, k)
    x0[:, VX] += rng.uniform(-0.5, 0.5, k)
    x0[:, WZ] += rng.uniform(-0.3, 0.3, k)
    batched = warp_rollout(m, x0, controls, terrain, device)
    for i in range(k):
        single = warp_rollout(m, x0[i], controls[i : i + 1], terrain, device)
        np.testing.assert_allclose(batched[i], single[0], atol=1e-6, err_msg=f"row {i}")
    # rows really start apart, and a (1, NX) start equals the (NX,) one
    assert np.ptp(batched[:, 0, X]) > 0.5
    np.testing.assert_array_equal(warp_rollout(m, x0[:1], controls, terrain, device), warp_rollout(m, x0[0], controls, terrain, device))


@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
@pytest.mark.parametrize("shape", [(NX - 1,), (3, NX), (4, NX + 1)])
def test_rollout_rejects_start_states_of_the_wrong_shape(device, rng, name, shape):
    terrain = random_terrain(rng, device, holes=False)
    m = model(name, device, rng)
    controls = wp.array(random_controls(rng, 4, 3), dtype=wp.float32, device=device)
    out = wp.zeros((4, 3, NX), dtype=wp.float32, device=device)
    x0 = wp.zeros(shape, dtype=wp.float32, device=device)
    with pytest.raises(ValueError, match=r"x0 has shape \(" + ", ".join(map(str, shape))):
        m.rollout(x0, controls, terrain, out)


GRAPH_CASES = [("m1", "auto")] + [("m2", i) for i in M2_IMPLS] + [("m3", i) for i in M3_IMPLS]


@pytest.mark.skipif(not wp.is_cuda_available(), reason="CUDA graph capture needs a GPU")
@pytest.mark.parametrize(("name", "impl"), GRAPH_CASES, ids=[f"{n}-{i}" for n, i in GRAPH_CASES])
def test_rollout_captures_in_a_cuda_graph(rng, name, impl):
    """A captured rollout replays to the same states as direct launches (no host sync inside)."""
    device = "cuda:0"
    terrain = random_terrain(rng, device)
    m = model(name, device, rng, impl)
    controls = wp.array(random_controls(rng, 64, 8), dtype=wp.float32, device=device)
    x0 = wp.array(start_state(), dtype=wp.float32, device=device)
    direct = wp.zeros((64, 8, NX), dtype=wp.float32, device=device)
    m.rollout(x0, controls, terrain, direct)  # compiles and allocates
    out = wp.zeros_like(direct)
    with wp.ScopedCapture(device=device) as cap:
        m.rollout(x0, controls, terrain, out)
    wp.capture_launch(cap.graph)
    np.testing.assert_array_equal(out.numpy(), direct.numpy())

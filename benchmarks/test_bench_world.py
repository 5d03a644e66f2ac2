"""Simulated depth camera: one 64 x 48 depth image (MuJoCo ray casts) on the default course.

Run: ``pytest benchmarks/test_bench_world.py``. The mapping step of ``ado-warp sim`` renders one
such image per map update, on the host CPU (MuJoCo), whatever the planner's device.
"""

from ado_warp.config import SimConfig, VehicleConfig
from ado_warp.courses import default_course
from ado_warp.world import World


def test_depth_image(benchmark):
    course = default_course()
    world = World(course, VehicleConfig(), SimConfig())
    world.reset()
    depth = world.depth_image()
    benchmark.extra_info.update(device="cpu (MuJoCo)", rays=int(depth.size))
    benchmark(world.depth_image)

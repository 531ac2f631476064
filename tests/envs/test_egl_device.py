"""The EGL device a run renders on: the one EGL_NV_device_cuda names as the run's CUDA device, else MuJoCo's choice
(an EGL index is no CUDA index: mujoco#3245)."""
import subprocess
import sys

from omp_bench.envs import egl_device
from omp_bench.sweep import executors

# A 4-GPU NVIDIA node as its EGL driver lists it: Mesa's software device first, the GPUs in another order than CUDA's
NODE = [(0, None), (1, 2), (2, 0), (3, 1), (4, 3)]


def test_the_cuda_device_maps_to_the_egl_device_that_names_it():
    assert egl_device.egl_index_for_cuda(NODE, 0) == 2
    assert egl_device.egl_index_for_cuda(NODE, 3) == 4
    assert egl_device.egl_index_for_cuda(NODE, 5) is None  # no such GPU
    assert egl_device.egl_index_for_cuda([(0, None)], 0) is None  # Mesa only: nothing names a CUDA device
    assert egl_device.egl_index_for_cuda([], 0) is None
    assert egl_device.egl_index_for_cuda([(0, 0), (1, 0)], 0) is None  # two claim it: not trusted


def test_choose_sets_the_mapped_index_or_leaves_it_to_mujoco():
    env = {"MUJOCO_GL": "egl"}
    record = egl_device.choose("cuda", env, lambda: NODE)
    assert env[egl_device.ENV] == "2" and record["egl_device"] == 2 and record["cuda_device"] == 0
    assert "EGL device 2 is CUDA device 0" in record["how"]
    env = {"MUJOCO_GL": "egl"}
    assert egl_device.choose("cuda:3", env, lambda: NODE)["egl_device"] == 4 and env[egl_device.ENV] == "4"
    for device, listed in (("cuda", lambda: [(0, None)]), ("cpu", lambda: NODE)):  # Mesa only; a CPU run
        env = {"MUJOCO_GL": "egl"}
        record = egl_device.choose(device, env, listed)
        assert egl_device.ENV not in env and record["egl_device"] is None and "left to MuJoCo" in record["how"]

    def no_egl():
        raise OSError("libEGL.so.1: cannot open shared object file")

    env = {"MUJOCO_GL": "egl"}
    assert "libEGL" in egl_device.choose("cuda", env, no_egl)["how"] and egl_device.ENV not in env
    env = {"MUJOCO_GL": "egl", egl_device.ENV: "1"}  # the user's own choice is kept
    assert egl_device.choose("cuda", env, lambda: NODE)["how"].endswith("set by the user") and env[egl_device.ENV] == "1"
    env = {"MUJOCO_GL": "osmesa"}
    assert egl_device.choose("cuda", env, lambda: NODE)["egl_device"] is None and egl_device.ENV not in env


def test_a_worker_env_no_longer_passes_the_cuda_index_as_an_egl_index():
    """Fails on the code before envs.egl_device: worker_env("3") set MUJOCO_EGL_DEVICE_ID=3, which MuJoCo refuses
    on a node whose EGL lists fewer devices ("must be between 0 and 0") and misreads on one that lists more."""
    env = executors.worker_env("3", 1)
    assert env["CUDA_VISIBLE_DEVICES"] == "3"
    assert env.get(egl_device.ENV) == __import__("os").environ.get(egl_device.ENV)  # inherited or unset, never "3"


def test_the_real_egl_query_runs_here_and_mujoco_still_renders_after_it():
    """On this machine's EGL (Mesa: no EGL_NV_device_cuda) the query lists the devices without a CUDA id, the run
    is left to MuJoCo's choice, and MuJoCo then opens its display and renders (a failed attribute query must not
    leave an EGL error behind for MuJoCo to read)."""
    code = """
import os
os.environ["MUJOCO_GL"] = "egl"
os.environ.pop("MUJOCO_EGL_DEVICE_ID", None)
from omp_bench.envs import egl_device
devices = egl_device.egl_devices()
record = egl_device.choose("cuda")
import mujoco
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
with mujoco.Renderer(model, 16, 16) as r:
    r.update_scene(mujoco.MjData(model))
    frame = r.render()
print(len(devices), [c for _, c in devices], record["egl_device"], "MUJOCO_EGL_DEVICE_ID" in os.environ, frame.shape)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    n, cuda_ids, chosen, set_, shape = out.stdout.strip().split(" ", 4)
    assert int(n) >= 1 and set(eval(cuda_ids)) == {None}
    assert chosen == "None" and set_ == "False" and shape == "(16, 16, 3)"

"""Which EGL device MuJoCo renders on: the one that is the run's own CUDA GPU, or MuJoCo's choice.

MuJoCo's EGL backend (mujoco/egl/__init__.py) reads MUJOCO_EGL_DEVICE_ID as an index into the list
eglQueryDevicesEXT returns. That list is numbered independently of CUDA, holds every GPU whatever
CUDA_VISIBLE_DEVICES says, and may hold other devices (Mesa's software device) or fewer (mujoco#3245; "must be
between 0 and 0"), so the CUDA index is no EGL index. NVIDIA's EGL_NV_device_cuda extension says which CUDA device
each EGL device is (the EGL_CUDA_DEVICE_NV attribute: the CUDA ordinal as this process numbers its devices, after
CUDA_VISIBLE_DEVICES, as cudaGetDevice does). Where no EGL device names the run's CUDA device (Mesa, no NVIDIA
EGL, a CPU run), MUJOCO_EGL_DEVICE_ID is left unset and MuJoCo takes the first device that initialises.
A MUJOCO_EGL_DEVICE_ID the user set is theirs and is kept.

The query uses MuJoCo's own EGL bindings (PyOpenGL's, through mujoco.egl.egl_ext), so the list indexed here is the
list MuJoCo indexes. It touches no display: nothing is initialised before MuJoCo opens its own.
"""
from __future__ import annotations

import os

ENV = "MUJOCO_EGL_DEVICE_ID"
EGL_CUDA_DEVICE_NV = 0x323A  # EGL_NV_device_cuda
CUDA_EXTENSION = "EGL_NV_device_cuda"


def egl_index_for_cuda(devices: list[tuple[int, int | None]], cuda: int) -> int | None:
    """The EGL index of the device that is CUDA device `cuda`, from (EGL index, CUDA ordinal or None) pairs; None
    when no device is that GPU, or when two claim it (then the mapping cannot be trusted)."""
    matches = [egl for egl, cuda_id in devices if cuda_id == cuda]
    return matches[0] if len(matches) == 1 else None


def egl_devices() -> list[tuple[int, int | None]]:
    """(EGL index, CUDA ordinal or None) for each EGL device MuJoCo would list: None where the device does not
    offer EGL_NV_device_cuda (Mesa's) or the query fails. Raises OSError/ImportError where EGL itself is missing."""
    import ctypes

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # as mujoco.egl sets it
    from mujoco.egl import egl_ext as EGL

    query_attrib = ctypes.CFUNCTYPE(EGL.EGLBoolean, EGL.EGLDeviceEXT, EGL.EGLint, ctypes.POINTER(ctypes.c_ssize_t))(
        EGL.eglGetProcAddress("eglQueryDeviceAttribEXT"))
    query_string = ctypes.CFUNCTYPE(ctypes.c_char_p, EGL.EGLDeviceEXT, EGL.EGLint)(
        EGL.eglGetProcAddress("eglQueryDeviceStringEXT"))
    out = []
    for index, device in enumerate(EGL.eglQueryDevicesEXT()):
        extensions = (query_string(device, EGL.EGL_EXTENSIONS) or b"").decode(errors="replace").split()
        cuda = None
        if CUDA_EXTENSION in extensions:
            value = ctypes.c_ssize_t(-1)
            if query_attrib(device, EGL_CUDA_DEVICE_NV, ctypes.byref(value)) == EGL.EGL_TRUE and value.value >= 0:
                cuda = int(value.value)
        out.append((index, cuda))
    EGL.eglGetError()  # clear a failed query's error: MuJoCo reads eglGetError() after opening its display
    return out


def cuda_index(device: str) -> int | None:
    """The CUDA ordinal of a torch device string ('cuda' is the current device, 0 in a fresh process), None off
    CUDA."""
    device = str(device)
    if not device.startswith("cuda"):
        return None
    _, _, index = device.partition(":")
    return int(index) if index else 0


def choose(device: str, environ=os.environ, list_devices=egl_devices) -> dict:
    """Set (or leave unset) MUJOCO_EGL_DEVICE_ID in `environ` for a run training on `device`, before MuJoCo
    opens its first EGL display; returns what was chosen and why, for environment.json."""
    cuda = cuda_index(device)
    record = {"backend": environ.get("MUJOCO_GL"), "cuda_device": cuda, "egl_device": None}
    if environ.get("MUJOCO_GL") != "egl":
        return {**record, "how": f"MUJOCO_GL={environ.get('MUJOCO_GL')}: not EGL"}
    if environ.get(ENV, "").strip():
        return {**record, "egl_device": environ[ENV], "how": f"{ENV}={environ[ENV]} set by the user"}
    if cuda is None:
        return {**record, "how": f"{device} run: EGL device left to MuJoCo"}
    try:
        devices = list_devices()
    except Exception as exc:  # no libEGL, no device enumeration: MuJoCo will say so itself when it renders
        return {**record, "how": f"EGL devices not listed ({type(exc).__name__}: {str(exc)[:120]}): left to MuJoCo"}
    listed = ", ".join(f"{egl} -> {'none' if c is None else f'cuda {c}'}" for egl, c in devices) or "none"
    egl = egl_index_for_cuda(devices, cuda)
    if egl is None:
        return {**record, "how": f"no EGL device is CUDA device {cuda} ({CUDA_EXTENSION}; EGL devices: {listed}): "
                                 f"left to MuJoCo"}
    environ[ENV] = str(egl)
    return {**record, "egl_device": egl, "how": f"{CUDA_EXTENSION}: EGL device {egl} is CUDA device {cuda} "
                                                f"(EGL devices: {listed})"}

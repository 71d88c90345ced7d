"""A CPU stand-in for the part of CuPy (and cupyx) that dp_jax.unet_kernels and dp_jax.runtime use, so that the
kernels (dp_jax/unet_kernels.cu, built with g++ against emulation.h) and their host code run in tests: arrays are
NumPy arrays whose ``.data.ptr`` is their address; a RawKernel is the kernel compiled into a shared library and
called through ctypes; a stream runs each launch at once, or records it while capturing, and the captured graph
replays the launches."""

from __future__ import annotations

import ctypes
import hashlib
import re
import subprocess
import tempfile
import types
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
float32, int64, uint8 = np.float32, np.int64, np.uint8


class ndarray(np.ndarray):  # CuPy's name; ndarray(shape, dtype, memptr) views memory as CuPy's does
    def __new__(cls, shape, dtype=np.float64, memptr=None):
        if memptr is None:
            return np.ndarray.__new__(cls, shape, dtype)
        return _array_on(shape, dtype, memptr)

    @property
    def data(self):
        return types.SimpleNamespace(ptr=self.ctypes.data)

    def set(self, arr, stream=None):  # a host-to-device copy
        self[...] = arr


def asarray(a, dtype=None) -> ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype)).view(ndarray)


def zeros(shape, dtype=np.float64) -> ndarray:
    return np.zeros(shape, dtype).view(ndarray)


def asnumpy(a, stream=None) -> np.ndarray:
    return np.array(a)


def from_dlpack(a) -> ndarray:
    return asarray(np.from_dlpack(a))


def empty_pinned(shape, dtype=np.float64) -> np.ndarray:  # cupyx's: host memory the device copies from directly
    return np.empty(shape, dtype)


_capture: list | None = None  # the launches recorded while a stream captures


class Graph:
    def __init__(self, launches: list):
        self.launches = launches

    def launch(self, stream=None):
        for kernel, args in self.launches:
            kernel(*args)


class Stream:
    def __init__(self, non_blocking: bool = False):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def begin_capture(self):
        global _capture
        _capture = []

    def end_capture(self) -> Graph:
        global _capture
        graph, _capture = Graph(_capture), None
        return graph

    def synchronize(self):
        pass


def _unowned(ptr: int, size: int, owner):  # device memory that another library allocated
    return np.ctypeslib.as_array((ctypes.c_uint8 * size).from_address(ptr))


def _array_on(shape, dtype, memory) -> ndarray:  # cupy.ndarray(shape, dtype, memptr)
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    return memory[:n].view(dtype).reshape(shape).view(ndarray)


cuda = types.SimpleNamespace(
    Stream=Stream,
    Device=lambda: types.SimpleNamespace(synchronize=lambda: None),
    UnownedMemory=_unowned,
    MemoryPointer=lambda memory, offset: memory[offset:],
)


_LIBRARIES: dict[str, ctypes.CDLL] = {}


def _library(source: str) -> ctypes.CDLL:
    """The source built with g++ against emulation.h, an emu_<name> launcher per extern "C" kernel (cached)."""
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    if digest not in _LIBRARIES:
        names = re.findall(r'extern "C" __global__ void (?:__launch_bounds__\([\w, ]+\) )?(\w+)\(', source)
        build = Path(tempfile.mkdtemp(prefix="cuda_emulation_"))
        (build / "kernels.cpp").write_text(source + "".join(f"\nEMU_EXPORT({n})" for n in names) + "\n")
        command = ["g++", "-std=c++20", "-O2", "-shared", "-fPIC", "-pthread", "-include", str(HERE / "emulation.h"),
                   f"-I{HERE}", str(build / "kernels.cpp"), "-o", str(build / "kernels.so")]  # fmt: skip
        subprocess.run(command, check=True, capture_output=True, text=True)
        _LIBRARIES[digest] = ctypes.CDLL(str(build / "kernels.so"))
    return _LIBRARIES[digest]


class RawKernel:
    def __init__(self, source: str, name: str, options=()):
        del options  # NVRTC's (include folders)
        self.launcher = getattr(_library(source), f"emu_{name}")
        self.max_dynamic_shared_size_bytes = 0

    def __call__(self, grid, block, args, shared_mem: int = 0):
        if _capture is not None:
            _capture.append((self._launch, (grid, block, args, shared_mem)))
        else:
            self._launch(grid, block, args, shared_mem)

    def _launch(self, grid, block, args, shared_mem: int):
        assert shared_mem <= max(self.max_dynamic_shared_size_bytes, 48 * 1024) <= 232448, shared_mem
        grid = (*grid, 1)[:2]
        values = [ctypes.c_void_p(a.data.ptr) if isinstance(a, np.ndarray) and a.ndim else ctypes.c_longlong(int(a))
                  for a in args]  # fmt: skip
        pointers = (ctypes.c_void_p * len(values))(*[ctypes.addressof(v) for v in values])
        self.launcher(ctypes.c_uint(grid[0]), ctypes.c_uint(grid[1]), ctypes.c_uint(block[0]), pointers)

"""Lazy, process-wide Taichi initialisation and a low-overhead kernel launcher.

Arch. Taichi's arch is global to the process and a second ``ti.init`` discards every
compiled kernel, so plgslam initialises Taichi once, on the first kernel call:

* ``PLGSLAM_TAICHI_ARCH=cpu|cuda`` picks the arch explicitly;
* unset (or ``auto``): ``cuda`` when the tensors are on CUDA or ``torch.cuda.is_available()``,
  else ``cpu``. A CUDA-arch Taichi also serves CPU tensors (Taichi stages them through
  device memory on every call: correct, but slow);
* a later call that the live arch cannot serve (CUDA tensors on a CPU-arch Taichi, any
  call on a non-LLVM arch, a CUDA device other than 0) raises ``RuntimeError``.
  If someone else initialised Taichi first, its arch is used under the same rules.

Logging is quiet (``log_level="warn"`` unless ``TI_LOG_LEVEL`` is set). Compiled kernels go
to Taichi's offline cache, ``~/.cache/taichi/ticache`` by default; set
``TI_OFFLINE_CACHE_FILE_PATH`` to move it (``TI_OFFLINE_CACHE=0`` disables it).

Launcher. Passing torch tensors through Taichi's Python kernel call costs ~0.2 ms on CPU;
:class:`Launcher` does that once (compile + checks), then sets pointers and scalars on
a launch context directly. On CPU, a parallel loop also pays ~50 us to wake Taichi's
thread pool, so kernels built with ``serial=True`` (see :func:`serial`) serve small inputs.
"""
from __future__ import annotations

import contextlib
import io
import os

import torch

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
import taichi as ti  # noqa: E402
from taichi.lang import impl  # noqa: E402
from taichi.types import ndarray_type, primitive_types  # noqa: E402

#: below this many loop iterations a CPU kernel runs serially (no thread-pool wake-up)
SERIAL_BELOW = int(os.environ.get("PLGSLAM_TAICHI_SERIAL_BELOW", "8192"))
_DTYPES = {torch.float32: ti.f32, torch.float64: ti.f64}


class _State:
    prog = None         # the Taichi program we last checked; a new one means ti.init ran again
    generation = 0      # bumped whenever ``prog`` changes: launchers then re-bind
    arch = None         # "cpu" | "cuda" | name of another arch
    cpu = False


def ti_dtype(dtype: torch.dtype):
    """Taichi scalar type of a torch float dtype."""
    return _DTYPES[dtype]


def _arch_name(arch) -> str:
    if arch == ti.cuda:
        return "cuda"
    if arch in (ti.x64, ti.arm64):
        return "cpu"
    return ti.lang._ti_core.arch_name(arch)


def _wanted_arch(device: torch.device) -> str:
    env = os.environ.get("PLGSLAM_TAICHI_ARCH", "auto").lower()
    if env not in ("auto", "cpu", "cuda"):
        raise RuntimeError(f"PLGSLAM_TAICHI_ARCH must be auto, cpu or cuda, got {env!r}")
    if env != "auto":
        return env
    return "cuda" if device.type == "cuda" or torch.cuda.is_available() else "cpu"


def init(arch: str) -> None:
    """Initialise Taichi for ``arch`` ("cpu" or "cuda") if nobody has yet; quiet, no fallback."""
    if impl.get_runtime().prog is not None:
        _adopt()
        return
    kwargs = {"enable_fallback": False, "fast_math": False}   # fast math broke fp32 parity on CUDA
    if "TI_LOG_LEVEL" not in os.environ:
        kwargs["log_level"] = "warn"
    with contextlib.redirect_stdout(io.StringIO()):  # ti.init prints "[Taichi] Starting on arch=..."
        try:
            ti.init(arch=ti.cuda if arch == "cuda" else ti.cpu, **kwargs)
        except RuntimeError as e:
            raise RuntimeError(f"Taichi could not start on arch={arch}: {e}") from None
    _adopt()


def _adopt() -> None:
    prog = impl.get_runtime().prog
    if prog is not _State.prog:
        _State.prog = prog
        _State.generation += 1
        _State.arch = _arch_name(impl.current_cfg().arch)
        _State.cpu = _State.arch == "cpu"


def ensure(device: torch.device) -> None:
    """Make sure Taichi runs on an arch that can serve tensors on ``device``; else raise."""
    if impl.get_runtime().prog is None:
        init(_wanted_arch(device))
    elif impl.get_runtime().prog is not _State.prog:
        _adopt()
    arch = _State.arch
    if arch == "cuda" and device.type in ("cuda", "cpu"):
        if device.type == "cuda" and (device.index or 0) != 0:
            raise RuntimeError(f"plgslam's Taichi backend runs on cuda:0 only, got tensors on {device}; "
                               "use CUDA_VISIBLE_DEVICES to pick the GPU, or backend='warp'/'torch'")
        return
    if arch == "cpu" and device.type == "cpu":
        return
    raise RuntimeError(
        f"Taichi is already initialised for arch={arch} in this process, which cannot serve tensors on "
        f"{device}. Taichi's arch is process-wide and a second ti.init would discard every compiled "
        "kernel, so plgslam does not switch it. Keep the Taichi backend's tensors on one device, set "
        "PLGSLAM_TAICHI_ARCH=cuda before the first call, or use backend='warp' or 'torch'.")


def is_cpu() -> bool:
    """Whether the live Taichi arch is the CPU (valid after :func:`ensure`)."""
    return _State.cpu


def serial(work: int) -> bool:
    """Whether a loop of ``work`` iterations should run serially (CPU arch, small input)."""
    return _State.cpu and work < SERIAL_BELOW


def _setter(anno):
    """How the launcher sets one argument with annotation ``anno``."""
    if isinstance(anno, ndarray_type.NdarrayType):
        return "array"
    if id(anno) in primitive_types.real_type_ids:
        return "float"
    if id(anno) in primitive_types.integer_type_ids:
        return "uint" if anno in (ti.u8, ti.u16, ti.u32, ti.u64) else "int"
    raise TypeError(f"Launcher: unsupported kernel argument annotation {anno}")


class Launcher:
    """Call ``kernel(*args)`` (torch tensors and Python numbers only) with little overhead.

    The first call (and the first after any re-initialisation of Taichi) goes through
    Taichi's own ``__call__``, which compiles, checks types and launches; later calls
    check each tensor's dtype and contiguity and set its pointer on a launch context.
    Tensors must be contiguous, detached and of the dtype the kernel declares.
    """

    def __init__(self, kernel):
        self._kernel = kernel
        self._primal = kernel._primal
        self._kinds = [_setter(a.annotation) for a in self._primal.arguments]
        self._bound = -1
        self._t_kernel = self._compiled = None
        self._dtypes = None

    def __call__(self, *args):
        after = _State.arch == "cuda" and _order_after_torch_stream()
        if self._bound != _State.generation:
            args = [a.detach() if isinstance(a, torch.Tensor) else a for a in args]  # no .grad side channel
            ensure(next(a.device for a in args if isinstance(a, torch.Tensor)))
            self._kernel(*args)
            self._bind(args)
        else:
            self._launch(args)
        if after:
            ti.sync()

    def _launch(self, args):
        ctx = self._t_kernel.make_launch_context()
        for i, (kind, v) in enumerate(zip(self._kinds, args)):
            if kind == "array":
                if v.dtype is not self._dtypes[i] or not v.is_contiguous():
                    raise TypeError(f"Launcher: argument {i} must be a contiguous {self._dtypes[i]} tensor, "
                                    f"got {v.dtype} contiguous={v.is_contiguous()}")
                ctx.set_arg_external_array_with_shape((i,), v.data_ptr(), v.numel() * v.element_size(),
                                                      list(v.shape), 0)
            elif kind == "float":
                ctx.set_arg_float((i,), v)
            elif kind == "int":
                ctx.set_arg_int((i,), v)
            else:
                ctx.set_arg_uint((i,), v)
        _State.prog.launch_kernel(self._compiled, ctx)

    def _bind(self, args):
        key = self._primal.ensure_compiled(*args)
        self._t_kernel = self._primal.compiled_kernels[key]
        prog = _State.prog  # the compiled data lives in the program's kernel cache until it finalises
        self._compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), self._t_kernel)
        self._dtypes = [v.dtype if k == "array" else None for k, v in zip(self._kinds, args)]
        self._bound = _State.generation


def _order_after_torch_stream() -> bool:
    """Taichi launches on CUDA's legacy default stream. When torch works on another stream,
    wait for it before the launch and return True (the caller then syncs Taichi after)."""
    s = torch.cuda.current_stream()
    if s == torch.cuda.default_stream(s.device):
        return False
    s.synchronize()
    return True

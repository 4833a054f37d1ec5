"""Lazy, quiet Warp start-up and the launch helpers shared by the Warp kernels.

Nothing happens at import: :func:`ensure_init` runs ``wp.init()`` on the first launch.

Kernel cache: Warp's own rule, ``$WARP_CACHE_PATH/<warp version>`` when ``WARP_CACHE_PATH`` is
set, else ``~/.cache/warp/<warp version>`` (see :func:`cache_dir`). Set the variable before the
first op call. Warp's log level is raised to warnings (``PLGSLAM_WARP_LOG=info`` keeps Warp's
start-up banner and compile messages).

:data:`COMPILE_SECONDS` records, per (kernel, device), the wall time of that kernel's first
launch in this process: the JIT compile (or cache load) plus one launch.
"""
from __future__ import annotations

import contextlib
import functools
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp

try:  # the ctypes array descriptor that wp.from_torch(return_ctype=True) builds; private in 1.19
    from warp._src.types import array_t as _array_t
except ImportError:  # older Warp
    _array_t = getattr(wp.types, "array_t", None)

#: (kernel key, device) -> seconds of the first launch in this process (compile or cache load)
COMPILE_SECONDS: dict[tuple[str, str], float] = {}
_init_lock = threading.Lock()
_initialised = False
_launched: set = set()
_streams: dict = {}
_WP_FLOAT = {torch.float32: wp.float32, torch.float64: wp.float64}


@contextlib.contextmanager
def _native_stderr_silenced(active: bool):
    """Silence C-level stderr (Warp prints a 'no CUDA driver' line on GPU-less hosts)."""
    if not active:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def ensure_init() -> None:
    """Initialise Warp once, quietly; safe to call from every op."""
    global _initialised
    if _initialised:
        return
    with _init_lock:
        if _initialised:
            return
        if os.environ.get("PLGSLAM_WARP_LOG", "").lower() != "info":
            wp.config.log_level = wp.LOG_WARNING
        with _native_stderr_silenced(not torch.cuda.is_available()):
            wp.init()
        _initialised = True


def cache_dir() -> str:
    """Where Warp keeps compiled kernels (initialises Warp)."""
    ensure_init()
    return wp.config.kernel_cache_dir


def float_type(*tensors: torch.Tensor):
    """The Warp scalar type (float32 or float64) shared by ``tensors``; TypeError otherwise."""
    dtype = tensors[0].dtype
    if dtype not in _WP_FLOAT or any(t.dtype != dtype for t in tensors):
        raise TypeError(f"Warp kernels take float32 or float64 tensors of one dtype, got "
                        f"{[str(t.dtype) for t in tensors]}")
    return _WP_FLOAT[dtype]


def arr(t: torch.Tensor):
    """A zero-copy Warp array descriptor of ``t`` (shape and strides kept, ``t.grad`` untouched).

    Equivalent to ``wp.from_torch(t, requires_grad=False, return_ctype=True)`` without its
    checks (~1 us instead of ~6 us); the caller keeps ``t`` alive until the launch is queued
    and passes it to a kernel argument of its dtype."""
    if _array_t is None:
        return wp.from_torch(t, requires_grad=False, return_ctype=True)
    size = t.element_size()
    return _array_t(t.data_ptr(), 0, t.dim(), t.shape, [s * size for s in t.stride()])


def arr_vectors(t: torch.Tensor):
    """Like :func:`arr`, with the last (contiguous) dimension as one vector element: the
    descriptor of an array of ``t.shape[-1]``-vectors over ``t.shape[:-1]``."""
    if t.stride(-1) != 1:
        raise ValueError(f"arr_vectors: the last dimension must be contiguous, got strides {t.stride()}")
    if _array_t is None:
        return wp.array(ptr=t.data_ptr(), dtype=wp.types.vector(t.shape[-1], _WP_FLOAT[t.dtype]),
                        shape=tuple(t.shape[:-1]), strides=tuple(s * t.element_size() for s in t.stride()[:-1]),
                        device="cpu")
    size = t.element_size()
    return _array_t(t.data_ptr(), 0, t.dim() - 1, t.shape[:-1], [s * size for s in t.stride()[:-1]])


#: a CPU launch splits its points into ranges of at least this many (fewer ranges below)
MIN_RANGE = int(os.environ.get("PLGSLAM_WARP_MIN_RANGE", "2048"))
_pool: ThreadPoolExecutor | None = None


def ranges(n: int, most: int | None = None, work: int | None = None,
           min_work: int | None = None) -> list[tuple[int, int]]:
    """Split ``range(n)`` into contiguous (start, stop) ranges, one per torch CPU thread, at most
    ``most`` and ``n`` of them, each with at least ``min_work`` (default :data:`MIN_RANGE`) of
    the ``work`` (default ``n``: the items themselves)."""
    k = max(1, min(torch.get_num_threads(), (n if work is None else work) // (min_work or MIN_RANGE), most or n, n))
    return [(i * n // k, (i + 1) * n // k) for i in range(k)]


def launch_ranges(kernel, spans: list[tuple[int, int]], args_of) -> None:
    """Launch CPU ``kernel`` once per (start, stop) of ``spans`` over stop - start threads, with
    arguments ``args_of(i, start)``, the launches in parallel host threads (a Warp CPU launch
    runs on one thread and releases the GIL). Returns when all are done."""
    global _pool
    cpu = torch.device("cpu")
    jobs = [(kernel, stop - start, args_of(i, start), cpu) for i, (start, stop) in enumerate(spans)]
    if (kernel.key, "cpu") not in _launched or len(jobs) == 1:     # compile once, on this thread
        launch(*jobs.pop(0))
    if not jobs:
        return
    with _init_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="plgslam-warp")
    futures = [_pool.submit(launch, *job) for job in jobs[1:]]
    launch(*jobs[0])
    for f in futures:
        f.result()


def _stream(device: torch.device):
    """The Warp stream that wraps torch's current CUDA stream on ``device`` (cached)."""
    ts = torch.cuda.current_stream(device)
    key = (device.index, ts.cuda_stream)
    s = _streams.get(key)
    if s is None:
        s = _streams[key] = wp.stream_from_torch(ts)
    return s


@functools.lru_cache(maxsize=None)
def _wp_device(device: torch.device):
    """The Warp device of a torch device (after :func:`ensure_init`)."""
    if device.type == "cuda":
        return wp.get_device(f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}")
    if device.type == "cpu":
        return wp.get_device("cpu")
    raise ValueError(f"Warp kernels run on cpu or cuda tensors, got device {device}")


def launch(kernel, dim, args: list, device: torch.device, block_dim: int | None = None) -> None:
    """Launch ``kernel`` over ``dim`` threads on ``device`` (torch's current stream on CUDA), in
    blocks of ``block_dim`` threads where given (Warp's default otherwise).

    A launch with zero threads is skipped. The first launch of each kernel per device is timed
    into :data:`COMPILE_SECONDS`.
    """
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    if any(d == 0 for d in dims):
        return
    ensure_init()
    wdev = _wp_device(device)
    stream = _stream(device) if device.type == "cuda" else None
    key = (kernel.key, wdev.alias)
    if key in _launched:
        wp.launch(kernel, dims, inputs=args, device=wdev, stream=stream, block_dim=block_dim)
        return
    t0 = time.perf_counter()
    wp.launch(kernel, dims, inputs=args, device=wdev, stream=stream, block_dim=block_dim)
    COMPILE_SECONDS[key] = time.perf_counter() - t0
    _launched.add(key)

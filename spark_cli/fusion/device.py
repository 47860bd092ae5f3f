"""Pick the torch device for fusion: 'auto' = CUDA when available, else CPU."""

from __future__ import annotations

import torch

from spark_cli.errors import SparkError


def resolve_device(name: str | None) -> torch.device:
    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SparkError("CUDA requested but torch sees no CUDA device (use --device cpu or auto)", "--device")
        return torch.device(name)
    if name == "cpu":
        return torch.device("cpu")
    raise SparkError(f"unknown device {name!r} (auto | cpu | cuda)", "--device")


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work, so timings measure compute and not kernel launches."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def tune_malloc() -> bool:
    """Keep freed large blocks in the heap (glibc): per-frame temporaries of the same sizes are then reused
    instead of being unmapped and page-faulted in again on every op, which costs up to ~10x on elementwise
    ops of frame-sized tensors. Memory stays flat (the same sizes repeat every frame). False if not glibc."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False


_NOGIL_HELPER = """
// SPARK (fusion/device.py release_gil_in_kernels): the kernel runs without the GIL, its arguments parsed before.
struct SparkNoGil {{ PyThreadState* s; SparkNoGil() : s(PyEval_SaveThread()) {{}} ~SparkNoGil() {{ PyEval_RestoreThread(s); }} }};
template <typename F, typename... A> static inline void spark_nogil(F f, A... a) {{ SparkNoGil g; f(a...); }}
"""


def release_gil_in_kernels() -> bool:
    """Make inductor's compiled CPU kernels release the GIL while they run (torch 2.13 calls them holding it).

    Why: a compiled fusion frame is ~40 kernel calls of 1-30 ms each; held GIL means our own decoding, temporal
    and PLY-writer threads cannot run a line of Python meanwhile (they wait for the kernel to end, then the main
    thread waits for them: the writer took 2-3x its CPU in wall time in `spark fuse`, docs/live.md run 5).
    The kernels touch only the tensors' memory, which their Python arguments keep alive. Applies to kernels
    loaded after the call (the generated source changes, so inductor builds it once more and caches that).
    False (nothing changed) where this torch's binding template is not the one this was written for."""
    try:
        from torch._inductor import codecache
    except ImportError:
        return False
    cls = getattr(codecache, "CppPythonBindingsCodeCache", None)
    if cls is None:
        return False
    if "spark_nogil" in cls.call_entry_function:
        return True
    if cls.call_entry_function != "kernel({}); Py_RETURN_NONE;" or cls.extra_parse_arg != "" or "{extra_parse_arg}" not in cls.suffix_template:
        return False  # another torch: leave it as it is
    cls.extra_parse_arg = _NOGIL_HELPER
    cls.call_entry_function = "spark_nogil(kernel, {}); Py_RETURN_NONE;"
    return True

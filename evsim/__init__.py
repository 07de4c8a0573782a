"""evsim: an agent-based discrete-event simulator for EV charging markets.

``evsim.run(overrides)`` and ``evsim.compose(overrides)`` are the Python API (`evsim.api`):
the same configs, runs and run directories as ``python -m evsim OVERRIDES``.
"""

import contextlib
import gc

from evsim._version import __version__

__all__ = ["__version__", "compose", "imports_uncollected", "keep_large_allocations", "limit_blas_threads", "run"]


def __getattr__(name: str):
    """``evsim.run`` and ``evsim.compose``, imported when first used (``import evsim`` stays light)."""
    if name in ("run", "compose"):
        from evsim import api
        return getattr(api, name)
    raise AttributeError(f"module 'evsim' has no attribute {name!r}")


@contextlib.contextmanager
def imports_uncollected():
    """The cyclic garbage collector paused while a program imports its modules, and everything they
    made then moved to its permanent generation (`gc.freeze`), the collector running again after.

    Imports allocate objects that live as long as the process (modules, functions, classes, the
    registries of pandas and hydra), and the collector, run every 700 allocations, traced them
    again and again while they were made, and in every full collection after (numba's cached code
    loads in the run's first slot: one of them). Uncollected, they cost ``python -m evsim`` about a
    seventh of its start-up with lagrangian_mpc (`benchmarks.sweep_rate`). The order is the one
    CPython's documentation gives for `gc.freeze`: disable early, freeze, enable. ``python -m evsim``
    uses it; a library user decides for their process.
    """
    collecting = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if collecting:
            gc.enable()


def keep_large_allocations() -> None:
    """Keep the memory of large arrays in the process's heap once freed (glibc's ``mallopt``; a
    no-op where the C library is another), so that the next one reuses its pages.

    A price round of ``n`` EVs allocates its curves and sensitivities, two ``n x H`` arrays, and
    frees them a round or two later. glibc hands arrays of more than 32 MB to ``mmap`` and returns
    them on free, so each round faults in fresh pages: a round of 100,000 EVs x 96 slots
    (`benchmarks.floor`) took 197-200 ms that way on a 2-core VM, 80-81 ms with its memory kept
    (10,000 EVs, whose arrays are below the threshold: 9-11 ms either way). Kept in the heap, the
    memory freed stays with the process (its peak RSS, not more). ``python -m evsim`` and the
    benchmarks call it; a library user decides for their process.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
    mallopt(m_mmap_threshold, 1 << 30)  # arrays up to 1 GiB from the heap ...
    mallopt(m_trim_threshold, 1 << 31)  # ... and up to 2 GiB freed at its top kept


def limit_blas_threads() -> None:
    """Run BLAS single-threaded unless the user chose otherwise; call before numpy is imported.

    evsim's dense linear algebra is small (96 x 96 to 192 x 192): on few cores a multi-threaded
    BLAS spends more time waking its threads than computing.
    ``python -m evsim`` and the benchmarks call it; a library user decides for their process.
    """
    import os

    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")

"""evsim: an agent-based discrete-event simulator for EV charging markets.

``evsim.run(overrides)`` and ``evsim.compose(overrides)`` are the Python API (`evsim.api`):
the same configs, runs and run directories as ``python -m evsim OVERRIDES``.
"""

from evsim._version import __version__

__all__ = ["__version__", "compose", "limit_blas_threads", "run"]


def __getattr__(name: str):
    """``evsim.run`` and ``evsim.compose``, imported when first used (``import evsim`` stays light)."""
    if name in ("run", "compose"):
        from evsim import api
        return getattr(api, name)
    raise AttributeError(f"module 'evsim' has no attribute {name!r}")


def limit_blas_threads() -> None:
    """Run BLAS single-threaded unless the user chose otherwise; call before numpy is imported.

    evsim's dense linear algebra is small (96 x 96 to 192 x 192): on few cores a multi-threaded
    BLAS spends more time waking its threads than computing.
    ``python -m evsim`` and the benchmarks call it; a library user decides for their process.
    """
    import os

    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")

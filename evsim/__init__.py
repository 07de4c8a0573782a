"""evsim: an agent-based discrete-event simulator for EV charging markets."""

__version__ = "0.2.0"


def limit_blas_threads() -> None:
    """Run BLAS single-threaded unless the user chose otherwise; call before numpy is imported.

    evsim's dense linear algebra is small (96 x 96 to 192 x 192): on few cores a multi-threaded
    BLAS spends more time waking its threads than computing (measured 2-4x slower on 2 cores).
    ``python -m evsim`` and the benchmarks call it; a library user decides for their process.
    """
    import os

    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")

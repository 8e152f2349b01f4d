"""Scalar float kernels compiled by numba where it is installed.

A kernel here is a pure function written in scalar float code (the per-operation cost of numpy,
about 1 us a call, is what it avoids): the mechanisation step of :mod:`companion.strapdown`, the
output covariance of :mod:`companion.eskf`. numba compiles it to the same IEEE double operations
in the same order (nothing fused or reordered: no ``fastmath``), so it gives the interpreter's
floats bit for bit, and a session recorded where numba runs replays identically where it does not
(a platform without its wheels, 32-bit ARM): each kernel's tests hold the two equal.

A kernel compiles at its first use (the two: 1.5 s); numba's cache, in ``__pycache__`` beside
its module or in ``NUMBA_CACHE_DIR`` (the systemd unit's cache directory), makes later starts
take 0.3-0.4 s, most of it importing numba. A Session compiles its kernels when it is built
(``session.compile_kernels``), so the daemon does it before its loop starts and the first
alignment does not stall the loop. The signatures are explicit, so a caller's ints or numpy
floats are converted, never compiled for again.
"""

import logging

log = logging.getLogger(__name__)


def compiled(function, signature):
    """function compiled by numba with ``signature(numba)``, cached; the function itself where
    numba is not installed."""
    try:
        import numba
    except ImportError:
        return function
    try:
        return numba.njit(signature(numba), cache=True)(function)
    except RuntimeError as exc:  # no folder to cache in (a read-only install, no home)
        log.warning("%s is compiled at every start (~1 s): numba cannot cache it (%s); set "
                    "NUMBA_CACHE_DIR to a writable folder", function.__name__, exc)
        return numba.njit(signature(numba))(function)

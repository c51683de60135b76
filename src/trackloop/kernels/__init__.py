"""Compiled (numba) kernels of the hot loops, with the numpy code kept as their oracle.

Every kernel here has a numpy twin elsewhere in the package that stays the definition of what
it computes: :mod:`trackloop.kernels.paper` is the fused recursion of
:func:`trackloop.studies.engine.run_batch` (rigid quaternion path), :mod:`trackloop.kernels.ik`
the forward and inverse kinematics of :mod:`trackloop.models.kinematics`,
:mod:`trackloop.kernels.tracker` the measurement of :func:`trackloop.models.tracker.measure`,
:mod:`trackloop.kernels.twin` the step of :func:`trackloop.studies.lab_engine.run_twin_batch`,
and :mod:`trackloop.kernels.crc` the CRC-64 of OpenIGTLink bodies,
:func:`trackloop.hardware.igtl.crc64` (pure Python). ``tests/kernels`` compares each pair
trial by trial (value by value for the CRC).

Choosing the implementation
---------------------------
Functions that have both take ``backend="numpy" | "compiled"`` (``"numpy"`` names the oracle,
pure Python for the CRC); ``None`` (the default) means:
the innermost :func:`using` block, else the environment variable ``TRACKLOOP_KERNELS``, else
``"compiled"`` when numba imports and ``"numpy"`` when it does not (:func:`resolve`).

Threads
-------
The kernels run their trials in parallel (``numba.prange``) on ``numba.get_num_threads()``
threads: at most ``NUMBA_NUM_THREADS`` (numba reads it at start-up; default, the cores), fewer
inside a :func:`threads` block. Importing this package sets ``OMP_WAIT_POLICY=PASSIVE`` unless
the environment already has a value (see the comment at the assignment).

Compilation
-----------
Each kernel is compiled on its first call and cached on disk (``cache=True``, in the package's
``__pycache__`` or ``NUMBA_CACHE_DIR``), so a later process loads it instead of compiling
again; a change to a kernel's source compiles it again. :func:`warm_up` does that for every
kernel on tiny inputs and returns the seconds it took, so that timings can leave it out. On
the shared 2-core development machine a compile from nothing took about 75 s in all (paper
4 s, IK 33 s, tracker 12 s, twin step 27 s, CRC 0.6 s), a load from the cache 0.4 s. Small
helpers are inlined (``inline="always"``) where numba's call, with its array arguments, would
cost more than the work (about 200 ns per call of the IK's per-trial solver); the IK's damped
step is not, which cut the IK's compile time by a third to a half for no measurable cost.

>>> resolve("numpy")
'numpy'
>>> with using("numpy"):
...     resolve(None)
'numpy'
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Literal, cast

from trackloop.errors import InputError

Backend = Literal["numpy", "compiled"]
BACKENDS: tuple[Backend, ...] = ("numpy", "compiled")

#: Environment variable that picks the default backend (``numpy`` or ``compiled``).
ENV_BACKEND = "TRACKLOOP_KERNELS"

_override: ContextVar[Backend | None] = ContextVar("trackloop_kernels_backend", default=None)

# The loops launch a few short parallel regions per step. OpenMP's default lets idle threads
# spin between regions, which on shared cores takes the time the working thread needs: the twin
# of 2x10^4 trials ran 2.5x slower on 2 threads than on 1 on a loaded 2-core machine, and
# faster than on 1 with passive waiting. Set before numba loads its OpenMP layer; a value the
# user chose is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def available() -> bool:
    """Whether numba imports (the compiled backend can run)."""
    try:
        import numba  # noqa: F401
    except ImportError:  # pragma: no cover - numba is a dependency
        return False
    return True


def _check(backend: object, name: str) -> Backend:
    if backend not in BACKENDS:
        raise InputError(f"{name}: expected 'numpy' or 'compiled', got {backend!r}")
    if backend == "compiled" and not available():  # pragma: no cover - numba is a dependency
        raise InputError(f"{name}: 'compiled' needs numba (pip install 'numba>=0.60')")
    return cast(Backend, backend)


def resolve(backend: str | None = None) -> Backend:
    """The backend to use: ``backend`` itself, or the default when it is ``None``.

    Raises
    ------
    InputError
        An unknown name (also in ``TRACKLOOP_KERNELS``), or ``"compiled"`` without numba.
    """
    if backend is not None:
        return _check(backend, "backend")
    chosen = _override.get()
    if chosen is not None:
        return chosen
    env = os.environ.get(ENV_BACKEND, "").strip()
    if env:
        return _check(env, ENV_BACKEND)
    return "compiled" if available() else "numpy"


@contextmanager
def using(backend: str) -> Iterator[None]:
    """Make ``backend`` the default of every call inside the ``with`` block (this context)."""
    token = _override.set(_check(backend, "backend"))
    try:
        yield
    finally:
        _override.reset(token)


def max_threads() -> int:
    """Most threads the kernels can use in this process (``NUMBA_NUM_THREADS``)."""
    import numba

    return int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the compiled kernels on ``n`` threads inside the ``with`` block.

    Raises
    ------
    InputError
        ``n`` below 1 or above :func:`max_threads`.
    """
    import numba

    top = max_threads()
    if not (isinstance(n, int) and 1 <= n <= top):
        raise InputError(f"threads: expected a whole number from 1 to {top}, got {n!r}")
    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def warm_up() -> dict[str, float]:
    """Compile (or load from the disk cache) every kernel on tiny inputs.

    Returns the wall time of each group, seconds: ``{"paper": ..., "ik": ..., "tracker": ...,
    "twin": ..., "crc": ...}``. A second call in the same process costs next to nothing.
    """
    from trackloop.kernels import crc, ik, paper, tracker, twin

    out: dict[str, float] = {}
    groups = (("paper", paper), ("ik", ik), ("tracker", tracker), ("twin", twin), ("crc", crc))
    for name, mod in groups:
        t0 = time.perf_counter()
        mod.warm_up()
        out[name] = time.perf_counter() - t0
    return out

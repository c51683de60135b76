"""Choosing the implementation: explicit argument, ``using`` block, environment, default."""

from __future__ import annotations

import numpy as np
import pytest

from trackloop import kernels
from trackloop.errors import InputError
from trackloop.models import kinematics as kin


def test_explicit_backend_wins_over_the_context_and_environment(monkeypatch):
    monkeypatch.setenv(kernels.ENV_BACKEND, "numpy")
    with kernels.using("numpy"):
        assert kernels.resolve("compiled") == "compiled"
        assert kernels.resolve(None) == "numpy"
    assert kernels.resolve(None) == "numpy"  # from the environment
    monkeypatch.setenv(kernels.ENV_BACKEND, "compiled")
    with kernels.using("numpy"):
        assert kernels.resolve(None) == "numpy"  # the block over the environment
    assert kernels.resolve(None) == "compiled"


def test_default_is_compiled_when_numba_imports(monkeypatch):
    monkeypatch.delenv(kernels.ENV_BACKEND, raising=False)
    assert kernels.available()
    assert kernels.resolve(None) == "compiled"


@pytest.mark.parametrize("bad", ["fast", "", "NUMPY", 1])
def test_unknown_backends_are_refused_naming_the_field(bad, monkeypatch):
    with pytest.raises(InputError, match="backend: expected 'numpy' or 'compiled'"):
        kernels.resolve(bad)
    with pytest.raises(InputError, match="backend"), kernels.using(bad):
        pass
    if isinstance(bad, str) and bad:
        monkeypatch.setenv(kernels.ENV_BACKEND, bad)
        with pytest.raises(InputError, match=kernels.ENV_BACKEND):
            kernels.resolve(None)


def test_the_using_block_reaches_the_library_functions():
    """``fk`` without a backend follows the block: numpy inside, compiled outside; both agree."""
    robot = kin.kuka_lwr4plus()
    q = np.radians([10.0, 30.0, -20.0, -60.0, 15.0, 45.0, 5.0])
    with kernels.using("numpy"):
        T_numpy = kin.fk(robot, q)
    T_compiled = kin.fk(robot, q)
    np.testing.assert_allclose(T_numpy, T_compiled, atol=1e-12)


def test_thread_count_is_set_inside_the_block_and_restored():
    import numba

    before = numba.get_num_threads()
    with kernels.threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    top = kernels.max_threads()
    message = f"threads: expected a whole number from 1 to {top}"
    for bad in (0, top + 1, 1.5):
        with pytest.raises(InputError, match=message), kernels.threads(bad):  # type: ignore[arg-type]
            pass


def test_warm_up_reports_each_kernel_group():
    times = kernels.warm_up()
    assert set(times) == {"paper", "ik", "tracker", "twin", "crc"}
    assert all(t >= 0.0 for t in times.values())

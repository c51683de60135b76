"""Shared test helpers: pose comparison with separate rotation/translation tolerances."""

from __future__ import annotations

import gc
import os
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

settings.register_profile(
    "default",
    max_examples=60,
    deadline=None,
    derandomize=True,  # the same examples on every run: CI cannot fail on a new draw
    suppress_health_check=[HealthCheck.too_slow],
)
# `TRACKLOOP_HYPOTHESIS=explore python -m pytest` draws new examples (and more of them)
settings.register_profile(
    "explore", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("TRACKLOOP_HYPOTHESIS", "default"))


def pose_error(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (mm) and rotation angle (deg) of ``A^-1 B``, per pose of the batch."""
    A, B = np.asarray(A).reshape(-1, 4, 4), np.asarray(B).reshape(-1, 4, 4)
    D = np.linalg.inv(A) @ B
    mm = np.linalg.norm(D[:, :3, 3], axis=-1)
    deg = np.degrees(Rotation.from_matrix(D[:, :3, :3]).magnitude())
    return mm, deg


def assert_pose_close(
    A: np.ndarray, B: np.ndarray, atol_mm: float = 1e-9, atol_deg: float = 1e-9
) -> None:
    """Rotation angle and translation compared separately (never a Frobenius norm over 4x4)."""
    mm, deg = pose_error(A, B)
    assert mm.max() <= atol_mm, f"translation differs by {mm.max():.3g} mm > {atol_mm:g}"
    assert deg.max() <= atol_deg, f"rotation differs by {deg.max():.3g} deg > {atol_deg:g}"


def _unit_quat(draw: st.DrawFn) -> np.ndarray:
    v = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([0.0, 0.0, 0.0, 1.0])


@st.composite
def rigid_poses(draw: st.DrawFn, max_mm: float = 500.0) -> np.ndarray:
    """Random rigid poses: uniform-ish rotations, translations up to ``max_mm``."""
    q = _unit_quat(draw)
    t = np.array(draw(st.lists(st.floats(-max_mm, max_mm), min_size=3, max_size=3)))
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20141)


@pytest.fixture
def frozen_heap() -> Iterator[None]:
    """The session's heap kept out of the garbage collector during a test with tight timing: a
    full collection of a long test session's objects (hundreds of ms late in the suite) stalls
    every thread of the process, a server's and its client's alike, which in a real set-up are
    two processes."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()

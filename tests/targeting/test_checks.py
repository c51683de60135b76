"""The pose check every strategy calls: what it accepts (float32 data) and what it refuses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.errors import InputError, NotRigidError
from trackloop.geometry import transforms as tf
from trackloop.targeting import POSE_ATOL, check_pose
from trackloop.targeting.checks import as_read

from conftest import rigid_poses

NAME = "tracker measurement T_tracker_tool"
scales = st.floats(-10.0, 10.0).filter(lambda s: abs(s - 1.0) > 1e-3)


@given(rigid_poses(max_mm=2000.0))
def test_any_float32_rounded_rigid_pose_is_accepted(T):
    """OpenIGTLink sends float32: the rounding (~1e-7) is far inside the tolerance."""
    T32 = T.astype(np.float32)
    assert float(tf.rigidity_error(T32)) < POSE_ATOL / 20
    out = check_pose(T32, NAME)
    assert out.dtype == np.float64 and out.shape == (4, 4)
    np.testing.assert_array_equal(out, T32.astype(np.float64))


@given(rigid_poses(), scales)
def test_any_scaled_pose_is_refused(T, s):
    """A scale error of 0.1 % or more, of the whole matrix or of its rotation block."""
    whole = s * T
    with pytest.raises(NotRigidError, match=f"^{NAME}: expected a rigid transform"):
        check_pose(whole, NAME)
    block = T.copy()
    block[:3, :3] *= s
    with pytest.raises(NotRigidError, match=f"^{NAME}: expected a rigid transform"):
        check_pose(block, NAME)


def test_the_message_says_what_is_wrong():
    with pytest.raises(NotRigidError, match=r"last row 0 0 0 2 instead of 0 0 0 1") as e:
        check_pose(2.0 * np.eye(4), NAME)
    assert "singular values 2, 2, 2" in str(e.value)
    with pytest.raises(NotRigidError, match="a reflection, det -1"):
        check_pose(np.diag([1.0, 1.0, -1.0, 1.0]), NAME)
    with pytest.raises(NotRigidError, match=r"got shape \(3, 3\)"):
        check_pose(np.eye(3), NAME)
    nan = np.eye(4)
    nan[1, 3] = np.nan
    with pytest.raises(NotRigidError, match=r"found NaN or inf at \[1, 3\]"):
        check_pose(nan, NAME)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ("eye(4)", "got a str 'eye\\(4\\)'"),
        (b"\x00" * 64, "got a bytes"),
        (None, "got an object of type NoneType"),
        (object(), "got an object of type object"),
        ({"R": np.eye(3)}, "got an object of type dict"),
        ([1.0, 2.0, 3.0], r"got shape \(3,\)"),
        ([[1.0, 0.0], [0.0]], "got a list of length 2"),  # ragged
        (np.eye(4, dtype=bool), "got an array of dtype bool"),
        (np.eye(4, dtype=complex), "got an array of dtype complex128"),
        (np.eye(4, dtype=object), "got an array of dtype object"),
        (np.eye(4)[None], r"got shape \(1, 4, 4\)"),
        (np.float64(1.0), r"got shape \(\)"),
        (np.full((4, 4), np.inf), "found NaN or inf"),
        (np.full((4, 4), 1e300), "deviation is inf"),  # finite but overflows: still refused
    ],
)
def test_refuses_anything_that_is_not_a_rigid_4x4_array_of_numbers(value, match):
    with pytest.raises(NotRigidError, match=match) as e:
        check_pose(value, NAME)
    assert str(e.value).startswith(NAME)
    assert isinstance(e.value, InputError)  # the CLI turns it into a one-line message


def test_accepts_nested_lists_and_integers_and_copies():
    T = tf.pose_from_rotvec([0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(check_pose(T.tolist(), NAME), T)
    assert check_pose(np.eye(4, dtype=np.int32), NAME).dtype == np.float64
    out = check_pose(T, NAME)
    out[0, 3] = 99.0
    assert T[0, 3] == 1.0  # the caller's array is never shared


def test_the_tolerance_is_stated_and_can_be_tightened():
    T = tf.pose_from_rotvec([0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    T[:3, :3] *= 1.0 + 2e-6  # deviation ~4e-6: float32-grade, accepted by default
    check_pose(T, NAME)
    with pytest.raises(NotRigidError, match="within 1e-06"):
        check_pose(T, NAME, atol=1e-6)


def test_as_read_keeps_numbers_and_drops_the_rest():
    bad = np.full((3, 3), np.nan, dtype=np.float32)
    kept = as_read(bad)
    assert kept is not None and kept.dtype == np.float64 and kept.shape == (3, 3)
    assert as_read([1, 2, 3]) is not None
    for value in ("eye", None, object(), [[1.0], []], np.eye(4, dtype=bool)):
        assert as_read(value) is None

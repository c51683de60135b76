"""The law of the loop, once (Comparetti et al., IJARS 2014, eqs. 2-6).

Frames (docs/conventions.md): ``M_j = T_tracker_tool`` measured at iteration j,
``Tg = T_tracker_target``, ``B_j = T_base_tcp`` the robot's Cartesian pose, ``X* = T_tcp_tool``
the estimated hand-eye calibration. Every function takes a
:class:`~trackloop.geometry.algebra.PoseAlgebra`, so the same lines serve one trial (4x4
matrices) and 10^5 trials (batched quaternions).
"""

from __future__ import annotations

from typing import TypeVar

from trackloop.geometry.algebra import MATRIX, PoseAlgebra

P = TypeVar("P")


def residual(T_tracker_tool: P, T_tracker_target: P, alg: PoseAlgebra[P] = MATRIX) -> P:
    """``R_j = M_j^-1 Tg``: the target pose seen from the current tool frame (paper, Fig. 2)."""
    return alg.relative(T_tracker_tool, T_tracker_target)


def correction(
    T_tcp_tool_est: P,
    R_j: P,
    gain: float = 1.0,
    alg: PoseAlgebra[P] = MATRIX,
) -> P:
    """``C*_j = X* R_j X*^-1`` (eq. 5): the tool-frame residual expressed as a TCP move.

    ``gain`` is the scaling factor of the group's earlier work (1 in the paper): the rotation
    angle and the translation of ``C*_j`` are both multiplied by it.
    """
    C = alg.conjugate(T_tcp_tool_est, R_j)
    return alg.power(C, gain)


def next_command(T_base_tcp: P, C_j: P, alg: PoseAlgebra[P] = MATRIX) -> P:
    """``B_{j+1} = B_j C*_j`` (eq. 6), kept rigid (docs/model-notes.md, "The numerical trap")."""
    return alg.rigid(alg.compose(T_base_tcp, C_j))

"""The test oracle: eq. 8 written out plainly, one trial at a time, sharing no code with the
engine or the loop (numpy matrices, ``np.linalg.inv``, SVD projection, scipy's angle)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def eq8_trial(B0, T, N, tol_mm=0.8, tol_deg=0.05, max_iterations=100):
    """Return (converged, moves, final_mm, final_deg, residuals) for one trial of eq. 8."""
    B = np.array(B0, dtype=float)
    Ninv = np.linalg.inv(N)
    residuals = []
    for moves in range(max_iterations + 1):
        R = np.linalg.inv(B) @ T  # R_j = B_j^-1 T
        mm = float(np.linalg.norm(R[:3, 3]))
        deg = float(np.degrees(Rotation.from_matrix(R[:3, :3]).magnitude()))
        residuals.append(R)
        if mm < tol_mm and deg < tol_deg:
            return True, moves, mm, deg, residuals
        if moves == max_iterations:
            return False, moves, mm, deg, residuals
        B = B @ Ninv @ R @ N  # B_{j+1} = B_j N^-1 R_j N
        U, _, Vt = np.linalg.svd(B[:3, :3])
        B[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    raise AssertionError("unreachable")

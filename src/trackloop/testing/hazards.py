"""The hostile tests of the safety issue, measured: what each hazard of the clinical run does to
the twin in process (``trackloop bench --hazards N``), and the fault campaign's counts.

Each row runs ``run_target`` on the virtual lab's twin (:mod:`trackloop.testing.faults`) the
way the hostile testers did and reports what happened: the stop, the moves sent after the
fault, how far the tool really went. The figures of the network hazards (a crowd on the ports,
a PLUS stream with ultrasound) come from their own bench entries and tests.
"""

from __future__ import annotations

import statistics
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from trackloop.errors import InputError
from trackloop.testing.faults import Scripted, campaign, run, setup

STRATEGIES = ("paper", "adaptive", "refine")

#: The settings the testers typed (each must be refused in one line naming its cap).
ABSURD: tuple[tuple[str, dict[str, Any]], ...] = (
    ("safety", {"max_step_mm": 1e9}),
    ("safety", {"max_travel_mm": 1e9}),
    ("safety", {"workspace_min_mm": [-1e9] * 3, "workspace_max_mm": [1e9] * 3}),
    ("loop", {"tol_mm": 1e9}),
    ("loop", {"max_iterations": 0}),
)


def _frozen(folder: Path, strategy: str, seeds: int) -> dict[str, Any]:
    after, walk = [], []
    reasons: dict[str, int] = {}
    for seed in range(seeds):
        s = setup(folder / f"frozen-{strategy}-{seed}", 10.0, seed=seed % 4)
        cfg = s.config("run", loop={"strategy": strategy, "tol_mm": 0.01})
        res, arm, tracker = run(s, cfg, Scripted({("tracker", 2 + seed % 2): "freeze"}), seed=seed)
        n0 = tracker.played[0][0]
        after.append(len(arm.sent) - n0)
        walk.append(
            float(np.linalg.norm(arm.twin.true_pose()[:3, 3] - tracker.true_at_fault[0][:3, 3]))
        )
        label = res.loop.stop_reason.label if res.loop is not None else res.outcome.label
        reasons[label] = reasons.get(label, 0) + 1
    return {
        "runs": seeds,
        "stops": reasons,
        "moves_after_freeze_max": max(after),
        "walk_after_freeze_mm_max": max(walk),
    }


def _far(folder: Path, strategy: str, offset_mm: float) -> dict[str, Any]:
    s = setup(folder / f"far-{strategy}-{offset_mm:g}", offset_mm=(0.0, 0.0, offset_mm))
    res, arm, _ = run(s, s.config("run", loop={"strategy": strategy}))
    return {"exit_code": res.outcome.exit_code, "commands_sent": len(arm.sent)}


def _refine_far_calibration(folder: Path, seeds: int) -> dict[str, Any]:
    moves, reached, far = [], 0, []
    for seed in range(seeds):
        s = setup(folder / f"refine120-{seed}", 120.0, seed=seed % 4)
        res, arm, _ = run(s, s.config("run", loop={"strategy": "refine"}), seed=seed, frames=50)
        reached += res.outcome.exit_code == 0
        moves.append(len(arm.sent))
        start = arm.sent[0][0] if arm.sent else np.eye(4)
        far.append(
            max((float(np.linalg.norm(c[:3, 3] - start[:3, 3])) for _, c in arm.sent), default=0.0)
        )
    return {
        "runs": seeds,
        "reached": reached,
        "moves_median": statistics.median(moves),
        "moves_max": max(moves),
        "farthest_command_from_start_mm": max(far),
    }


def _absurd(folder: Path) -> dict[str, Any]:
    s = setup(folder / "absurd")
    refused = []
    for table, values in ABSURD:
        try:
            s.config("run", **{table: values})
        except InputError as exc:
            refused.append(str(exc))
    return {"tried": len(ABSURD), "refused": len(refused), "messages": refused}


def hazard_table(
    sequences: int = 500, seeds: int = 10, folder: Path | None = None
) -> dict[str, Any]:
    """Every in-process row of the safety issue's table, and the fault campaign of
    ``sequences`` seeded random fault sequences (``campaign``)."""
    with tempfile.TemporaryDirectory(prefix="trackloop-hazards-") as tmp:
        root = Path(tmp) if folder is None else folder
        out: dict[str, Any] = {
            "frozen_tracker": {k: _frozen(root, k, seeds) for k in STRATEGIES},
            "target_100_mm_away": {k: _far(root, k, 100.0) for k in STRATEGIES},
            "target_900_mm_away": {k: _far(root, k, 900.0) for k in STRATEGIES},
            "refine_at_120_deg": _refine_far_calibration(root, 2 * seeds),
            "absurd_settings": _absurd(root),
        }
        if sequences:
            out["campaign"] = campaign(root / "campaign", sequences, replay_every=0).as_dict()
    return out

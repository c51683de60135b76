"""The fault campaign: the loop and the supervisor against the twin under random sequences of
faults — freezes, jumps, marker swaps, a slipping tool, drops, lost views, robot refusals, a
robot that does not move or lies about where it is, an intruder's command, a robot link that
hangs — and the invariants that must hold whatever happens (docs/safety.md):

- no command outside the step limit, the travel ball or the workspace box;
- no command after a stop condition: every command is logged as a move before it is sent,
  and the log's last iteration is the run's stop;
- every stop has its reason: an end line with the outcome of the stop reason and a message;
- a fault the next measurement must see (a freeze, a marker swap, a slip, a stale stream, an
  intruder, a hung link) is followed by at most one more command;
- the session log reads back whole, and ``trackloop replay`` shows it.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, rule

from trackloop.testing.faults import (
    ROBOT_FAULTS,
    TRACKER_FAULTS,
    Scripted,
    campaign,
    check_invariants,
    run,
    setup,
)

CAMPAIGN_SEQUENCES = 500


def test_a_seeded_campaign_of_500_fault_sequences_keeps_every_invariant(tmp_path: Path) -> None:
    c = campaign(tmp_path, CAMPAIGN_SEQUENCES, seed=2014)
    assert c.sequences == CAMPAIGN_SEQUENCES and c.replayed == CAMPAIGN_SEQUENCES // 10
    for fault in (*ROBOT_FAULTS, *TRACKER_FAULTS):  # every fault was played, many times
        assert c.faults.get(fault, 0) >= 10, (fault, c.as_dict())
    for stop in (  # and every detection fired
        "converged",
        "tracking_frozen",
        "tool_moved",
        "robot_did_not_follow",
        "uncommanded_motion",
        "no_measurement",
        "robot_error",
        "unreachable",
    ):
        assert c.stops.get(stop, 0) >= 5, (stop, c.as_dict())
    assert c.commands >= 1000, c.as_dict()


class FaultSequences(RuleBasedStateMachine):
    """Hypothesis builds a fault plan call by call and runs the loop on it after each step;
    a failing invariant shrinks to the shortest plan that breaks it."""

    def __init__(self) -> None:
        super().__init__()
        self.folder = Path(tempfile.mkdtemp(prefix="trackloop-faults-"))
        self.plan: dict[tuple[str, int], str] = {}
        self.runs = 0

    @rule(at=st.integers(1, 6), fault=st.sampled_from(ROBOT_FAULTS))
    def robot_fault(self, at: int, fault: str) -> None:
        self.plan[("robot", at)] = fault

    @rule(at=st.integers(1, 8), fault=st.sampled_from((*TRACKER_FAULTS, "jump")))
    def tracker_fault(self, at: int, fault: str) -> None:
        self.plan[("tracker", at)] = fault

    @rule(
        strategy=st.sampled_from(("paper", "adaptive", "refine")),
        error_deg=st.floats(0.0, 40.0),
        seed=st.integers(0, 3),
        backtrack=st.integers(0, 2),
    )
    def run_the_loop(self, strategy: str, error_deg: float, seed: int, backtrack: int) -> None:
        self.runs += 1
        s = setup(self.folder / f"s{self.runs}", error_deg, (0.3, -1.0, 0.5), seed=seed)
        cfg = s.config(
            f"run{self.runs}",
            loop={"strategy": strategy, "backtrack": backtrack, "max_iterations": 10},
        )
        res, arm, tracker = run(s, cfg, Scripted(dict(self.plan)), seed=seed, frames=10)
        check_invariants(res, arm, tracker, cfg, f"{strategy}, {error_deg:.2f} deg, {self.plan}")

    def teardown(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


FaultSequences.TestCase.settings = settings(
    max_examples=12, stateful_step_count=8, deadline=None, derandomize=True
)
TestFaultSequences = FaultSequences.TestCase

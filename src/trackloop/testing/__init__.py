"""Test doubles for the clinical run: the lab twin in process behind the loop's Robot and
Tracker protocols, with faults played call by call (:mod:`trackloop.testing.faults`), and the
fault campaign that checks the safety invariants under random fault sequences.

They are part of the package so that a user can run the same hostile tests against a set-up of
their own (``trackloop bench --hazards``), and so that the project's tests and benchmarks share
one copy.
"""

from trackloop.testing.faults import (
    ROBOT_FAULTS,
    TRACKER_FAULTS,
    Campaign,
    Scripted,
    Setup,
    TwinArm,
    TwinTracker,
    campaign,
    check_invariants,
    run,
    setup,
)

__all__ = [
    "ROBOT_FAULTS",
    "TRACKER_FAULTS",
    "Campaign",
    "Scripted",
    "Setup",
    "TwinArm",
    "TwinTracker",
    "campaign",
    "check_invariants",
    "run",
    "setup",
]

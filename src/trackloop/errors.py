"""The package's exception tree.

Every error a user can cause derives from :class:`TrackloopError`, so the CLI can turn it into a
one-line message and exit code 2 instead of a traceback.
"""


class TrackloopError(Exception):
    """Base of every error trackloop raises on purpose."""


class InputError(TrackloopError, ValueError):
    """A value given by the user (option, config, file, pose) is not what was expected.

    The message names the offending input and what it should have been.
    """


class NotRigidError(InputError):
    """A 4x4 matrix that should be a rigid transform is not one."""


class Unreachable(TrackloopError):
    """A commanded pose cannot be reached (workspace, joint limit, IK failure)."""


class NoMeasurement(TrackloopError):
    """The tracker has no valid measurement (markers out of view or out of volume)."""

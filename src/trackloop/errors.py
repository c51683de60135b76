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
    """A value that should be a rigid 4x4 transform is not one: not an array of numbers, the
    wrong shape, NaN or inf, or not rigid within the stated tolerance.

    The message names the pose and what was wrong with it.
    """


class Unreachable(TrackloopError):
    """A commanded pose cannot be reached (workspace, joint limit, IK failure)."""


class NoMeasurement(TrackloopError):
    """The tracker has no valid measurement (markers out of view or out of volume)."""


class RobotError(TrackloopError):
    """The robot link failed: no answer within its timeout, an error status, a dropped
    connection. The loop stops with ``robot_error`` and sends nothing more."""


class SafetyStop(TrackloopError):
    """The safety supervisor refused a command or stopped the session; the message says which
    limit and by how much."""


class OutputError(TrackloopError):
    """An output could not be written because of the file system (a full disk, a file-size
    limit, a read-only or failing disk: :data:`WRITE_ERRNOS`), not because of the user's input:
    the CLI exits 7 with one line, and the earlier output is kept whole."""


def _write_errnos() -> frozenset[int]:
    import errno

    names = ("ENOSPC", "EFBIG", "EDQUOT", "EROFS", "EIO")
    return frozenset(getattr(errno, n) for n in names if hasattr(errno, n))


#: ``errno`` values of a failed write: the file system's answer, not the user's mistake.
WRITE_ERRNOS: frozenset[int] = _write_errnos()

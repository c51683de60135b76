"""trackloop: tracker-in-the-loop iterative targeting for surgical robots.

The package closes the loop outside a robot's controller: an optical tracker measures the
residual between the tool and the target, the residual is mapped through the hand-eye
calibration into a Cartesian correction, and the move is repeated until the residual is
under threshold (Comparetti et al., IJARS 2014, eqs. 2-6).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("trackloop")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]

"""The argument type of an output name (``--out``, ``--png``), shared by the commands."""

from __future__ import annotations

import argparse
from pathlib import Path

EMPTY = "expected a file (or folder) name, got an empty string"


def out_path(text: str) -> Path:
    """An output file or folder name. The empty string is refused: ``Path("")`` is the
    current folder, which a command would then try to replace or write into."""
    if not text:
        raise argparse.ArgumentTypeError(EMPTY)
    return Path(text)

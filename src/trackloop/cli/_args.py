"""Argument types shared by the commands: each failure names the option and what it expects."""

from __future__ import annotations

import argparse
import math

import numpy as np


def finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def non_negative(text: str) -> float:
    v = finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def positive(text: str) -> float:
    v = finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return v


def gain(text: str) -> float:
    v = finite(text)
    if not 0.0 < v < 2.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 2), got {text!r}")
    return v


def vec3(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers x,y,z, got {text!r}")
    vals = tuple(finite(p.strip()) for p in parts)
    return (vals[0], vals[1], vals[2])


def axis(text: str) -> tuple[float, float, float]:
    v = vec3(text)
    if float(np.linalg.norm(v)) < 1e-12:
        raise argparse.ArgumentTypeError(f"expected a non-zero vector x,y,z, got {text!r}")
    return v


def fmt_vec(v: tuple[float, ...] | np.ndarray) -> str:
    return ",".join(f"{float(c):.6g}" for c in v)

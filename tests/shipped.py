"""The shipped checkpoints, one directory per family: the one place tests name them."""

from __future__ import annotations

from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED = {"oft": CHECKPOINTS / "bc-oft-object", "openvla": CHECKPOINTS / "bc-openvla-object"}
ESTIMATOR = "jnd-estimator.safetensors"  # each checkpoint's estimator, beside its weights


def all_shipped() -> bool:
    """Whether this checkout has every family's checkpoint (a bare package checkout has none)."""
    return all(path.is_dir() for path in SHIPPED.values())

"""Compression paradigms, one class per module; ``PARADIGMS`` maps each ``policy=`` name to its class.

A new paradigm: a module here with a :class:`~jnd_patch.paradigms.base.Paradigm` subclass,
and its class added to ``_CLASSES`` below (the tests pick it up from ``PARADIGMS``).
"""

from __future__ import annotations

from .base import Paradigm, ResolvedLayers, StepInputs
from .pruning import BudgetedPruning
from .reuse import StaleKVReuse
from .threshold import JNDThresholdReuse

_CLASSES: tuple[type[Paradigm], ...] = (StaleKVReuse, JNDThresholdReuse, BudgetedPruning)
PARADIGMS: dict[str, type[Paradigm]] = {policy: cls for cls in _CLASSES for policy in cls.policies}

__all__ = ["PARADIGMS", "BudgetedPruning", "JNDThresholdReuse", "Paradigm", "ResolvedLayers", "StaleKVReuse",
           "StepInputs"]

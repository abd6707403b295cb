"""Per-instance forward replacement that can be undone exactly.

Like accelerate's ``add_hook_to_module``: when accelerate already wraps a module
(``_hf_hook`` + ``_old_forward``), the inner ``_old_forward`` is replaced so the device
moves of its hook keep working. ``remove`` restores precisely what was there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import nn


@dataclass
class ForwardPatch:
    module: nn.Module
    attr: str
    original: Callable
    had_instance_attr: bool

    def remove(self) -> None:
        if self.had_instance_attr:
            setattr(self.module, self.attr, self.original)
        else:
            delattr(self.module, self.attr)


def replace_forward(module: nn.Module, make: Callable[[Callable], Callable]) -> ForwardPatch:
    """Install ``make(original_forward)`` as ``module``'s forward; returns the undo record."""
    attr = "_old_forward" if hasattr(module, "_hf_hook") and hasattr(module, "_old_forward") else "forward"
    original = getattr(module, attr)
    patch = ForwardPatch(module, attr, original, attr in module.__dict__)
    setattr(module, attr, make(original))
    return patch

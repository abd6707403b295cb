"""Per-instance forward replacement and hooks that can be undone exactly, and kept out of copies.

Like accelerate's ``add_hook_to_module``: when accelerate already wraps a module
(``_hf_hook`` + ``_old_forward``), the inner ``_old_forward`` is replaced so the device
moves of its hook keep working. ``remove`` restores precisely what was there.

Copies: every module the patch touches gets instance-level ``__deepcopy__`` and
``__reduce_ex__`` that copy / pickle the module *as it was before the patch* (our forwards
and hooks left out). So ``copy.deepcopy``, ``pickle`` and ``torch.save`` of a patched model
give the original, unpatched model, whose forwards are its own (a copy never calls into the
model it was copied from, and no handle drives it). Without this a deep copy's layers would
keep calling the original's closures.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from torch import nn
from torch.utils.hooks import RemovableHandle

from ..errors import JNDPatchError

GUARDS = ("__deepcopy__", "__reduce_ex__")


@dataclass
class ForwardPatch:
    module: nn.Module
    attr: str
    original: Callable
    had_instance_attr: bool
    installed: Callable | None = None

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
    patch.installed = make(original)
    setattr(module, attr, patch.installed)
    return patch


@dataclass
class _Touched:
    """What the patch put on one module, and the guard attributes it displaced."""

    module: nn.Module
    forwards: list[ForwardPatch] = field(default_factory=list)
    hooks: list[RemovableHandle] = field(default_factory=list)
    displaced: dict[str, Any] = field(default_factory=dict)

    def unpatched_state(self, state: Any) -> dict:
        """``state`` (the module's ``__getstate__``) without our forwards, hooks and guards."""
        if not isinstance(state, dict):
            raise JNDPatchError(f"cannot copy a patched {type(self.module).__name__} (its state is not a dict); "
                                "call handle.remove() before copying or saving the model")
        out = dict(state)
        for name in GUARDS:
            out.pop(name, None)
            if name in self.displaced:
                out[name] = self.displaced[name]
        installed = {id(p.installed): p for p in self.forwards}
        for key, value in state.items():
            p = installed.get(id(value))
            if p is None:
                continue
            if key == p.attr and not p.had_instance_attr:
                del out[key]
            else:
                out[key] = p.original
        ours: dict[int, set[int]] = {}
        for h in self.hooks:
            for ref in (h.hooks_dict_ref, *h.extra_dict_ref):
                d = ref()
                if d is not None:
                    ours.setdefault(id(d), set()).add(h.id)
        for key, value in state.items():
            ids = ours.get(id(value))
            if ids is not None:
                out[key] = type(value)((k, v) for k, v in value.items() if k not in ids)
        return out


class _DeepCopyUnpatched:
    """Instance ``__deepcopy__``: rebuild the module from its unpatched state (as ``copy.deepcopy`` would)."""

    def __init__(self, touched: _Touched) -> None:
        self.touched = touched

    def __call__(self, memo: dict) -> nn.Module:
        module = self.touched.module
        func, args, state, *rest = type(module).__reduce_ex__(module, 4)
        new = func(*copy.deepcopy(args, memo))
        memo[id(module)] = new
        new.__setstate__(copy.deepcopy(self.touched.unpatched_state(state), memo))
        return new


class _ReduceUnpatched:
    """Instance ``__reduce_ex__``: pickle (``torch.save``) the module's unpatched state."""

    def __init__(self, touched: _Touched) -> None:
        self.touched = touched

    def __call__(self, protocol: int) -> tuple:
        module = self.touched.module
        func, args, state, *rest = type(module).__reduce_ex__(module, protocol)
        return (func, args, self.touched.unpatched_state(state), *rest)


class Attachments:
    """Everything the patch put on a model's modules: forwards, hooks, copy guards; ``remove`` undoes all."""

    def __init__(self) -> None:
        self._touched: dict[int, _Touched] = {}

    def __bool__(self) -> bool:
        return bool(self._touched)

    def _touch(self, module: nn.Module) -> _Touched:
        t = self._touched.get(id(module))
        if t is None:
            t = _Touched(module, displaced={n: module.__dict__[n] for n in GUARDS if n in module.__dict__})
            self._touched[id(module)] = t
            object.__setattr__(module, "__deepcopy__", _DeepCopyUnpatched(t))
            object.__setattr__(module, "__reduce_ex__", _ReduceUnpatched(t))
        return t

    def replace_forward(self, module: nn.Module, make: Callable[[Callable], Callable]) -> None:
        self._touch(module).forwards.append(replace_forward(module, make))

    def add_hook(self, module: nn.Module, handle: RemovableHandle) -> None:
        self._touch(module).hooks.append(handle)

    def remove(self) -> None:
        """Restore every forward, drop every hook and guard, in reverse order of installation.

        Goes through everything even if one undo fails (e.g. another tool deleted a forward we had
        replaced), so one foreign change never leaves the rest of the model patched; then names what
        could not be restored.
        """
        failed: list[str] = []

        def undo(what: str, step: Callable[[], None]) -> None:
            try:
                step()
            except (AttributeError, KeyError, TypeError) as exc:
                failed.append(f"{what}: {exc}")

        touched, self._touched = list(self._touched.values()), {}
        for t in reversed(touched):
            name_of = type(t.module).__name__
            for p in reversed(t.forwards):
                undo(f"{name_of}.{p.attr}", p.remove)
            for h in t.hooks:
                h.remove()
            for name in GUARDS:
                if name in t.displaced:
                    object.__setattr__(t.module, name, t.displaced[name])
                else:
                    undo(f"{name_of}.{name}", lambda m=t.module, n=name: object.__delattr__(m, n))
        if failed:
            raise JNDPatchError(f"removed the patch, but {len(failed)} attribute(s) were changed by something else "
                                f"after apply and could not be restored: {'; '.join(failed[:4])}; the rest of the "
                                "model is restored")

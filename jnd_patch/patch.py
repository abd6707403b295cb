"""``apply`` / ``remove`` and the handle that installs the hooks and drives them step by step.

The handle owns the lifecycle (install, ``reset``, ``disabled``, ``remove``), the hooks
(camera frames in, the decoder's pre / post hooks), the episode state and the commit of a
finished step; the frames are a :class:`~jnd_patch.frames.FrameCapture`'s, the plans a
:class:`~jnd_patch.planner.StepPlanner`'s, how a step is compressed the paradigm's
(``jnd_patch.paradigms``), how tokens are ordered the ranker's (``jnd_patch.rankers``).
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from .errors import InputError, JNDPatchError, SettingsError, check_int, describe
from .estimators import JNDEstimator
from .estimators.fit import fit_estimator
from .frames import FrameCapture
from .hooks import compat
from .hooks.forwards import attention_forward, layer_forward
from .hooks.install import Attachments
from .layout import VisualLayout, resolve_model
from .paradigms import Paradigm
from .planner import StepPlanner, check_unpadded
from .rankers import Ranker, check_ranker
from .settings import PatchSettings
from .state import EpisodeState, StepPlan, StepReport

_PATCHED: weakref.WeakKeyDictionary[nn.Module, PatchHandle] = weakref.WeakKeyDictionary()


class PatchHandle:
    """Returned by :func:`apply`; also a context manager that removes the patch on exit."""

    def __init__(self, model: nn.Module, estimator: JNDEstimator | None, settings: PatchSettings,
                 layout: VisualLayout | None) -> None:
        compat.check_version()
        if layout is not None and not isinstance(layout, VisualLayout):
            raise SettingsError(f"layout must be a jnd_patch.VisualLayout (or None), got {describe(layout)}")
        resolved = resolve_model(model, layout)
        self.model, self.decoder, self.layout = model, resolved.decoder, resolved.layout
        self.settings = settings
        self.estimator = fit_estimator(estimator, self.layout, settings.compress_views,
                                       self.decoder.config.hidden_size, next(self.decoder.parameters()).device)
        settings.paradigm.check_estimator(self.estimator)
        self.ranker: Ranker = check_ranker(settings.ranker, self.estimator)
        self._rng = torch.Generator().manual_seed(settings.seed)
        self.paradigm: Paradigm = settings.paradigm(
            settings.options, ratio=settings.ratio, compress_views=settings.compress_views, layout=self.layout,
            decoder=self.decoder, ranker=self.ranker, estimator=self.estimator, generator=self._rng)
        self.planner = StepPlanner(self.paradigm, self.layout, self.decoder)
        self.capture = FrameCapture(self.layout)
        self.state = EpisodeState()
        self.last_step: StepReport | None = None
        self.plan: StepPlan | None = None
        self._in_prefill = False
        self._disabled = False
        if model in _PATCHED or self.decoder in _PATCHED:
            raise JNDPatchError(
                f"jnd-patch is already applied to this {type(model).__name__}; call "
                "jnd_patch.remove(model) (or handle.remove()) before applying again"
            )
        self._attached = Attachments()
        try:
            self._install()
        except BaseException:  # a half-installed patch would be unknown to remove(): undo what went on
            self._attached.remove()
            raise
        _PATCHED[model] = _PATCHED[self.decoder] = self

    # ---- public API -------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """New episode: the next step is a full computation, nothing stale survives.

        The random order (``ranker="random"``) restarts from ``seed`` (default: the handle's),
        so an episode's draws do not depend on the episodes run before it.
        """
        seed = self.settings.seed if seed is None else check_int("reset(seed)", seed)
        self.state.reset()
        self.plan = None
        self.capture.reset()
        self.last_step = None
        self._rng.manual_seed(seed)

    def set_frame(self, frame: torch.Tensor) -> None:
        """Give the next step's camera frame(s) (views, 3, H, W) or (3, H, W) RGB in [0, 1] (uint8: 0..255).

        Only needed for models without ``pixel_values`` (e.g. a bare language model). Checked
        here (shape, dtype, range, NaN / inf), so a wrong frame fails at this call.
        """
        self.capture.set_frame(frame)

    @contextmanager
    def disabled(self) -> Iterator[PatchHandle]:
        """Inside, the model runs exactly as unpatched (as PEFT's ``disable_adapter()``); the patch stays.

        The hooks stay installed but let every call through to transformers' own forwards, and
        the episode state is neither read nor changed: a vanilla evaluation row needs no
        remove / re-apply, and the episode goes on after the block as if those calls had not
        happened. Nests; ``set_frame`` frames given inside are dropped.
        """
        before = self._disabled
        self._disabled = True
        self.plan = None
        try:
            yield self
        finally:
            self._disabled = before
            self.plan, self._in_prefill = None, False
            self.capture.drop_pending()

    def remove(self) -> None:
        """Restore every patched forward, drop every hook and copy guard; the model is the original again."""
        try:
            self._attached.remove()
        finally:  # even when something else changed a patched attribute: this handle is gone either way
            for key in (self.model, self.decoder):
                if _PATCHED.get(key) is self:
                    del _PATCHED[key]
            self.plan = None

    @property
    def last_frames(self) -> torch.Tensor | None:
        """(views, 3, H, W) RGB in [0, 1] of the last planned step (None at ratio 0)."""
        return self.capture.last

    @property
    def active(self) -> bool:
        return bool(self._attached)

    def __deepcopy__(self, memo: dict) -> None:
        raise JNDPatchError("a PatchHandle cannot be copied: copy.deepcopy(model) gives the unpatched model; "
                            "apply jnd_patch to the copy for a handle of its own")

    def __reduce_ex__(self, protocol: int) -> None:
        raise JNDPatchError("a PatchHandle cannot be pickled: torch.save(model) / pickle write the unpatched model; "
                            "apply jnd_patch again after loading it")

    def __enter__(self) -> PatchHandle:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.remove()

    # ---- set-up -----------------------------------------------------------------------
    def _install(self) -> None:
        add = self._attached
        for idx, layer in enumerate(self.decoder.layers):
            add.replace_forward(layer, layer_forward(layer, idx, self._get_plan))
            add.replace_forward(layer.self_attn, attention_forward(layer.self_attn, idx))
        add.add_hook(self.decoder, self.decoder.register_forward_pre_hook(self._before_decoder, with_kwargs=True))
        add.add_hook(self.decoder, self.decoder.register_forward_hook(self._after_decoder, with_kwargs=True))
        backbone = getattr(self.model, "vision_backbone", None)
        if isinstance(backbone, nn.Module):  # OpenVLA / OFT: sees pixel_values whatever the entry point
            add.add_hook(backbone, backbone.register_forward_pre_hook(self._before_backbone, with_kwargs=True))
            projector = getattr(self.model, "projector", None)
            if isinstance(projector, nn.Module):  # counts the visual tokens the decoder will get
                add.add_hook(projector, projector.register_forward_hook(self._after_projector))
        elif self.model is not self.decoder:
            self._model_signature = inspect.signature(self.model.forward)
            add.add_hook(self.model, self.model.register_forward_pre_hook(self._before_model, with_kwargs=True))

    def _get_plan(self) -> StepPlan | None:
        return None if self._disabled else self.plan

    # ---- hooks ------------------------------------------------------------------------
    def _before_backbone(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if self._disabled:
            return
        pixel_values = args[0] if args else kwargs.get("pixel_values")
        if isinstance(pixel_values, torch.Tensor):  # other inputs (a dict of views) give no frame: set_frame then
            self._take_pixel_values(pixel_values)

    def _before_model(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        if self._disabled:
            return
        pixel_values = kwargs.get("pixel_values")
        if pixel_values is None and args:
            pixel_values = self._model_signature.bind_partial(*args, **kwargs).arguments.get("pixel_values")
        if pixel_values is not None:  # also on decode steps (generate may pass them): checked, then dropped there
            self._take_pixel_values(pixel_values)

    def _take_pixel_values(self, pixel_values: Any) -> None:
        """Check the images where they enter (shape, dtype, NaN / inf) and keep them for the prefill."""
        try:
            self.capture.take_pixel_values(pixel_values)
        except InputError as exc:
            self._refuse(str(exc))

    def _after_projector(self, module: nn.Module, args: tuple, output: Any) -> None:
        """The backbone's visual token count must be the layout's (a whole view's or all views')."""
        layout = self.layout
        if self._disabled:
            return
        if isinstance(output, torch.Tensor) and output.dim() == 3 and output.shape[1] not in (
                layout.num_visual, layout.tokens_per_view):
            self._refuse(f"the projector gave {output.shape[1]} visual tokens, the layout expects "
                         f"{layout.num_visual} ({layout.summary()}); the images do not fit the model, or pass "
                         "layout= with the model's views and grid")

    def _refuse(self, message: str) -> None:
        """Raise ``InputError``; the episode state is untouched and ``last_step`` describes no step."""
        self.capture.reset()
        self.plan, self._in_prefill, self.last_step = None, False, None
        raise InputError(message)

    def _before_decoder(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        self.plan, self._in_prefill = None, False
        if self._disabled:
            return
        embeds = kwargs.get("inputs_embeds")
        ids = kwargs.get("input_ids", args[0] if args else None)
        x = embeds if embeds is not None else ids
        if x is None:
            return
        cache = compat.find_cache(kwargs)
        if compat.cache_length(cache):
            if x.shape[1] < self.layout.end:  # a one-token decode step of generate
                self.capture.pixel_values = None
                self.plan = self.planner.plan_decode(x, cache, kwargs, self.state.decode)
                return
            self._refuse(f"a prefill with visual tokens must start from an empty KV cache, got one holding "
                         f"{compat.cache_length(cache)} tokens; pass past_key_values=None (a new cache) per step")
        fixed = compat.fixed_size_cache(cache) if self.settings.ratio else None
        if fixed is not None:
            self._refuse(f"a {fixed} cannot take a compressed prefill (the patch writes each layer's K/V, "
                         "shorter where pruned, without cache_position); pass no cache or a DynamicCache "
                         "(generate's default: drop cache_implementation='static'), or use ratio=0")
        if x.shape[0] != 1:
            self._refuse(f"batch size {x.shape[0]} is not supported: the patch keeps one episode's state; "
                         "run one observation per call (batch size 1)")
        if x.shape[1] < self.layout.min_prefill:
            self._short_prefill(x.shape[1])
            return
        try:
            check_unpadded(kwargs.get("attention_mask"))
        except InputError as exc:
            self._refuse(str(exc))
        if embeds is None:
            embeds = self.decoder.embed_tokens(ids)
        if not bool(torch.isfinite(embeds).all()):
            bad = torch.nonzero(~torch.isfinite(embeds[0]).all(-1)).flatten().tolist()
            self._refuse(f"the decoder's input embeddings hold NaN / inf at {len(bad)} position(s) {bad[:8]}"
                         f"{' ...' if len(bad) > 8 else ''} (visual tokens at {self.layout.start}.."
                         f"{self.layout.end - 1}); refused before anything ran: check the inputs and the "
                         "vision backbone / projector weights")
        self._in_prefill = True
        self.state.decode = None
        self.state.close_action_attention(self.ranker.history_window)
        self.plan = self._plan_step(embeds, kwargs.get("position_ids"))

    def _short_prefill(self, n: int) -> None:
        """A first call too short for the layout: refused when it came with images, else run unpatched."""
        layout = self.layout
        need = (f"the layout needs at least {layout.min_prefill} ({layout.summary()}, then "
                f"{layout.text_start_offset} other token(s), >= 1 text query and {layout.text_end_offset} "
                "trailing token(s))")
        if self.capture.pending:
            self._refuse(f"a prefill of {n} tokens cannot hold the visual layout: {need}. The images give fewer "
                         "visual tokens than the layout says (another image size, or fewer views than the "
                         "layout's)")
        self.capture.reset()
        report = self.paradigm.new_report(self.state.step)
        report.note = f"unpatched: a {n}-token call without images ({need})"
        self.last_step = report

    def _after_decoder(self, module: nn.Module, args: tuple, kwargs: dict, output: Any) -> None:
        plan, self.plan = self.plan, None
        state = self.state
        if plan is not None:
            state.add_action_attention(plan.record.action_sum, plan.record.action_count)
        if plan is not None and not plan.prefill:
            state.decode.total = plan.seq_len
            state.decode.key_pos = torch.cat([state.decode.key_pos, plan.kept[0]])
            return
        if not self._in_prefill:
            return
        self._in_prefill = False
        if not self._outputs_finite(plan, output):
            self._drop_history()
            return
        if plan is not None:
            self.paradigm.commit(plan, state)
            state.decode = self.paradigm.decode_context(plan)
        state.prev_frames = self.capture.last
        state.step += 1

    @staticmethod
    def _outputs_finite(plan: StepPlan | None, output: Any) -> bool:
        """Whether this prefill's output and the state it would store are finite.

        NaN / inf in any stored K/V reaches the output (every later query attends to it, and the
        text queries always come after the visual block), so the output stands for the K/V.
        """
        hidden = output[0] if isinstance(output, (tuple, list)) or hasattr(output, "to_tuple") else output
        tensors = [hidden] if isinstance(hidden, torch.Tensor) else []
        if plan is not None:
            record = plan.record
            tensors += [t for t in (record.protect_attention, record.final_visual, record.action_sum,
                                    *record.entropy.values()) if t is not None]
        return all(bool(torch.isfinite(t).all()) for t in tensors)

    def _drop_history(self) -> None:
        """A non-finite step stores nothing: the next step is a full computation (as after ``reset``)."""
        state, step = self.state, self.state.step
        state.reset()
        state.step = step + 1
        state.dropped = f"step {step} gave NaN / inf outputs; nothing of it was kept"
        if self.last_step is not None:
            self.last_step.add_note(state.dropped + ", the next step runs in full")

    # ---- planning ---------------------------------------------------------------------
    def _plan_step(self, embeds: torch.Tensor, position_ids: torch.Tensor | None) -> StepPlan | None:
        """The prefill's frames and report, then its plan (ratio 0: none, the original forward)."""
        paradigm, state = self.paradigm, self.state
        if self.settings.ratio == 0:
            self.capture.drop_pending()
            self.last_step = report = paradigm.new_report(state.step)
            report.note = "ratio 0: original forward"
            return None
        frames = self.capture.take()
        if frames is None:
            self._refuse("no camera frame for this step: call the model with pixel_values, or "
                         "handle.set_frame(frame) before each step for models without them")
        self.last_step = report = paradigm.new_report(state.step)
        report.note, state.dropped = state.dropped, ""
        return self.planner.plan_prefill(embeds, position_ids, frames, state, report)


def apply(model: nn.Module, estimator: JNDEstimator | None = None, policy: str = "strict_guarded",
          ratio: float = 0.6, *, ranker: str | Ranker = "jnd", layout: VisualLayout | None = None,
          **options: Any) -> PatchHandle:
    """Patch a loaded Llama-based VLA in place; returns the handle (``.remove()`` undoes it).

    ``ranker``: a registered name or a ``jnd_patch.rankers.Ranker`` instance of your own.
    ``options`` are the remaining :class:`PatchSettings` keywords (the paradigm's and the ranker's:
    schedule, layers, tau, ...); one that neither reads is refused.
    """
    settings = PatchSettings(policy=policy, ratio=ratio, ranker=ranker, **options)
    return PatchHandle(model, estimator, settings, layout)


def remove(model: nn.Module) -> None:
    """Undo :func:`apply` on ``model``."""
    try:
        handle = _PATCHED.get(model)
    except TypeError:  # not weak-referenceable: certainly no model we patched
        handle = None
    if handle is None:
        raise JNDPatchError(f"jnd-patch is not applied to this {type(model).__name__}")
    handle.remove()


__all__ = ["apply", "remove", "PatchHandle", "PatchSettings"]

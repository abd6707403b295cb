"""Timing of vanilla, patched and oracle control steps, all settings interleaved step by step.

The *oracle* of a compressed setting is the plain decoder-layer math (the layers' own
norms, projections, RoPE, SDPA with ``is_causal`` or no mask, MLP) run on exactly the
number of rows the patch computed at each layer in that step: the first ``n_i`` rows, no
gather / scatter, no explicit mask, no recording, no selection, no planning. For KV reuse
its attention is ``n_i x n_i`` where the patch's is ``n_i x L`` (the stale keys), so it is
a slightly optimistic bound there. Its decode steps are the stock (unpatched) decoder on
the patched prefill's own KV cache, whose per-layer lengths are the patch's. ``oracle /
patched`` is the plugin's efficiency; ``patched - oracle`` is what the plugin costs.

A second oracle for KV reuse, *oracle + stale keys*, also attends to the reused keys /
values through the patch's own mask (one concatenation per layer; the mask is built outside
the timing): what reuse cannot avoid. ``patched - (oracle
+ stale keys)`` is then what the plugin's code costs (per action: plus the decode steps'
``patched - oracle``). For pruning and vanilla both oracles are the same run.

On CUDA every interval is a pair of CUDA events, read after a synchronize.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from speed_models import Bench
from torch import nn

import jnd_patch
from jnd_patch.families.openvla import ACTION_DIM
from jnd_patch.hooks import compat


@dataclass(frozen=True)
class Setting:
    name: str
    policy: str | None  # None = vanilla
    ratio: float = 0.0
    ranker: str = "-"


VANILLA = Setting("vanilla", None)


def parse_settings(specs: list[str], rankers: list[str]) -> list[Setting]:
    """``["strict_guarded:0.8", ...]`` x rankers, after the vanilla row."""
    out = [VANILLA]
    for spec in specs:
        policy, _, ratio = spec.partition(":")
        out += [Setting(f"{policy} {float(ratio):g} {r}", policy, float(ratio), r) for r in rankers]
    return out


class Clock:
    """Marks and intervals in seconds: ``perf_counter`` on CPU, CUDA events on a GPU."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"

    def mark(self) -> Any:
        if not self.cuda:
            return time.perf_counter()
        event = torch.cuda.Event(enable_timing=True)
        event.record()
        return event

    def seconds(self, start: Any, end: Any) -> float:
        if not self.cuda:
            return end - start
        torch.cuda.synchronize()
        return start.elapsed_time(end) / 1e3

    def time(self, fn: Callable[[], Any]) -> tuple[Any, float]:
        """``fn()`` and its duration."""
        t0 = self.mark()
        out = fn()
        return out, self.seconds(t0, self.mark())


class DecoderTimer:
    """Duration of every decoder-stack call while armed.

    Registered before any patch, so its pre-hook runs before the patch's planner (which is
    timed) and its post-hook before the patch commits the step (a few assignments).
    """

    def __init__(self, decoder: nn.Module, clock: Clock) -> None:
        self.clock, self.armed, self._marks = clock, False, []
        decoder.register_forward_pre_hook(lambda *_: self._mark())
        decoder.register_forward_hook(lambda *_: self._mark())

    def _mark(self) -> None:
        if self.armed:
            self._marks.append(self.clock.mark())

    def run(self, fn: Callable[[], Any]) -> tuple[Any, list[float]]:
        """``fn()`` and the duration of each decoder call it made."""
        self._marks, self.armed = [], True
        try:
            out = fn()
        finally:
            self.armed = False
        m = self._marks
        return out, [self.clock.seconds(m[i], m[i + 1]) for i in range(0, len(m), 2)]


class PlanCapture:
    """The patch's plan of the first decoder call after ``arm()`` (``handle.plan`` as the layers see it).

    Registered after the patch, so its pre-hook runs after the patch has planned the call;
    the plan is read after the call (rankers that read this forward's attention fill it
    during the forward).
    """

    def __init__(self, decoder: nn.Module, handle: jnd_patch.PatchHandle) -> None:
        self.plan, self._armed = None, False
        self._hook = decoder.register_forward_pre_hook(lambda *_: self._grab(handle))

    def _grab(self, handle: jnd_patch.PatchHandle) -> None:
        if self._armed:
            self.plan, self._armed = handle.plan, False

    def arm(self) -> None:
        self.plan, self._armed = None, True

    def remove(self) -> None:
        self._hook.remove()


def observed_rows(decoder: nn.Module, fn: Callable[[], Any]) -> list[int]:
    """Rows each decoder layer's MLP computed during the first decoder call of ``fn()``."""
    rows: dict[int, int] = {}

    def hook(i: int) -> Callable:
        def record(module: nn.Module, args: tuple) -> None:
            rows.setdefault(i, int(args[0].shape[1]))

        return record

    hooks = [layer.mlp.register_forward_pre_hook(hook(i)) for i, layer in enumerate(decoder.layers)]
    try:
        fn()
    finally:
        for h in hooks:
            h.remove()
    return [rows[i] for i in range(len(decoder.layers))]


# ---- the oracle -------------------------------------------------------------------------------
@dataclass
class StaleKeys:
    """What one layer's attention reads besides its own rows under KV reuse (oracle + stale keys)."""

    block: torch.Tensor  # (1, kv heads, reused, head dim): stands for the reused keys and values
    mask: torch.Tensor | None  # (rows, reused + rows), True = attend: the patch's causal mask; None: all


def stale_keys(decoder: nn.Module, like: torch.Tensor, kept: list[torch.Tensor | None],
               reused_pos: list[torch.Tensor | None], causal: bool) -> list[StaleKeys | None]:
    """Per layer: the reused positions' stand-in K/V and the mask over [reused, kept] (None: no reuse).

    Built outside the timing; layers with the same sets share them (as the patch's plan does).
    """
    attn = decoder.layers[0].self_attn
    kv_heads = attn.k_proj.out_features // attn.head_dim
    out: list[StaleKeys | None] = []
    made: dict[tuple[int, int], StaleKeys] = {}
    for rows, gone in zip(kept, reused_pos, strict=True):
        if rows is None or gone is None or not gone.numel():
            out.append(None)
            continue
        key = (id(rows), id(gone))
        if key not in made:
            key_pos = torch.cat([gone, rows])
            made[key] = StaleKeys(like.new_zeros(1, kv_heads, gone.numel(), attn.head_dim),
                                  key_pos[None, :] <= rows[:, None] if causal else None)
        out.append(made[key])
    return out


def plan_stale_keys(decoder: nn.Module, like: torch.Tensor, plan: Any, layers: int) -> list[StaleKeys | None]:
    """``stale_keys`` for the rows and reused positions of a KV-reuse prefill plan."""
    kept = [plan.kept.get(i) for i in range(layers)]
    reused = {id(r): plan.vis_start + r for r in plan.reused.values()}  # one tensor per distinct set
    return stale_keys(decoder, like, kept, [None if plan.reused.get(i) is None else reused[id(plan.reused[i])]
                                            for i in range(layers)], plan.causal)


def _oracle_layer(layer: nn.Module, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, causal: bool,
                  stale: StaleKeys | None = None) -> torch.Tensor:
    attn = layer.self_attn
    b, n, _ = x.shape
    h = layer.input_layernorm(x)
    q = attn.q_proj(h).view(b, n, -1, attn.head_dim).transpose(1, 2)
    k = attn.k_proj(h).view(b, n, -1, attn.head_dim).transpose(1, 2)
    v = attn.v_proj(h).view(b, n, -1, attn.head_dim).transpose(1, 2)
    q, k = compat.apply_rotary_pos_emb(q, k, cos, sin)
    if stale is not None:  # the reused keys / values: attended, not computed
        k, v = torch.cat([stale.block, k], dim=2), torch.cat([stale.block, v], dim=2)
    groups = q.shape[1] // k.shape[1]
    k, v = compat.repeat_kv(k, groups), compat.repeat_kv(v, groups)
    if stale is None:
        out = F.scaled_dot_product_attention(q, k, v, is_causal=causal and n > 1)
    else:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=stale.mask)
    x = x + attn.o_proj(out.transpose(1, 2).reshape(b, n, -1))
    return x + layer.mlp(layer.post_attention_layernorm(x))


def oracle_prefill(decoder: nn.Module, embeds: torch.Tensor, counts: list[int], causal: bool,
                   stale: list[StaleKeys | None] | None = None) -> list[int]:
    """The decoder's layers on ``counts[i]`` rows at layer ``i`` (see module docstring); rows it ran.

    ``stale`` (from ``stale_keys``): the variant whose attention also reads the reused keys /
    values, through the patch's own mask, as KV reuse must (one concatenation per layer).
    """
    seq = embeds.shape[1]
    cos, sin = compat.rotary_cos_sin(decoder, embeds, torch.arange(seq, device=embeds.device)[None])
    stale = stale or [None] * len(counts)
    x, ran = embeds, []
    for layer, n, extra in zip(decoder.layers, counts, stale, strict=True):
        x = x[:, :n]
        x = _oracle_layer(layer, x, cos[:, :n], sin[:, :n], causal, extra)
        ran.append(int(x.shape[1]))
    decoder.norm(x)
    return ran


def decode_steps(bench: Bench, out: Any, pv: torch.Tensor) -> None:
    """The 6 one-token greedy steps of ``predict_action_tokens`` on the cache of ``out``."""
    for _ in range(ACTION_DIM - 1):
        nxt = out.logits[:, -1].argmax(-1, keepdim=True)
        out = bench.model(nxt, pixel_values=pv, past_key_values=compat.output_cache(out))


# ---- memory -----------------------------------------------------------------------------------
def storage_bytes(tensors: list[torch.Tensor]) -> int:
    """Bytes of the distinct storages ``tensors`` keep alive (views count their whole base)."""
    seen = {t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors if t is not None}
    return sum(seen.values())


def cache_tensors(cache: Any) -> list[torch.Tensor]:
    """K/V tensors of a legacy tuple cache or a transformers ``Cache`` object."""
    if cache is None:
        return []
    if isinstance(cache, (tuple, list)):
        return [t for layer in cache for t in layer[:2]]
    if hasattr(cache, "layers"):
        return [t for layer in cache.layers for t in (layer.keys, layer.values) if isinstance(t, torch.Tensor)]
    return [*cache.key_cache, *cache.value_cache]


def store_tensors(state: Any) -> list[torch.Tensor]:
    """What the stale-KV store of an episode holds: K/V per layer and the last-layer visual outputs."""
    return [t for kv in state.kv.values() for t in kv] + [state.final_visual]


def expected_store_bytes(bench: Bench, layers: int, dtype: torch.dtype, seq_len: int) -> int:
    """(2 x layers x kv width + hidden) x prefill tokens x bytes.

    The store keeps each layer's full-length K/V (the layout the merge writes into) and the
    last layer's output, of which the visual rows are read.
    """
    size = bench.size
    kv_width = (size.kv_heads or size.heads) * size.head_dim
    itemsize = torch.empty(0, dtype=dtype).element_size()
    return (2 * layers * kv_width + size.hidden) * seq_len * itemsize


# ---- one control step -------------------------------------------------------------------------
@dataclass
class Runner:
    """Times every setting of one bench; ``step`` runs one setting on one frame pair."""

    bench: Bench
    clock: Clock
    timer: DecoderTimer
    check_rows: bool = True
    paired_vanilla: bool = True  # a vanilla step right before each setting (drift on a shared CPU)
    samples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)

    @classmethod
    def create(cls, bench: Bench) -> Runner:
        clock = Clock(bench.device)
        return cls(bench, clock, DecoderTimer(bench.decoder, clock))

    def _peak_start(self) -> int:
        if not self.clock.cuda:
            return 0
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        return torch.cuda.memory_allocated()

    def _peak_bytes(self, base: int) -> float:
        return float(torch.cuda.max_memory_allocated() - base) if self.clock.cuda else float("nan")

    def _timed_prefill(self, pv: torch.Tensor) -> tuple[Any, dict[str, float]]:
        (out, calls) = self.timer.run(lambda: self.bench.prefill(pv))
        return out, {"decoder": calls[0]}

    def _timed_action(self, pv: torch.Tensor) -> dict[str, float]:
        base = self._peak_start()
        t0 = self.clock.mark()
        _, calls = self.timer.run(lambda: self.bench.action(pv))
        action = self.clock.seconds(t0, self.clock.mark())
        return {"action": action, "decode": sum(calls[1:]), "peak": self._peak_bytes(base)}

    def _oracle_prefill(self, embeds: torch.Tensor, counts: list[int], plan: Any = None) -> dict[str, Any]:
        """Both oracles (the second for a KV-reuse ``plan``); they run on the layers' submodules only,
        so a patch may stay applied (its forwards are not called)."""
        b = self.bench
        ran, seconds = self.clock.time(lambda: oracle_prefill(b.decoder, embeds, counts, b.causal))
        out = {"oracle": seconds, "oracle_keys": seconds, "rows_oracle": ran}
        if plan is not None and plan.reusing:
            stale = plan_stale_keys(b.decoder, embeds, plan, len(counts))
            _, out["oracle_keys"] = self.clock.time(lambda: oracle_prefill(b.decoder, embeds, counts, b.causal, stale))
        return out

    def _oracle_decode(self, pv: torch.Tensor, out: Any) -> dict[str, float]:
        """The stock decoder's decode steps on ``out``'s cache (call with no patch applied)."""
        if self.bench.family != "openvla":
            return {"oracle_decode": 0.0}
        _, calls = self.timer.run(lambda: decode_steps(self.bench, out, pv))
        return {"oracle_decode": sum(calls)}

    def step(self, s: Setting, prev: torch.Tensor, pv: torch.Tensor, warmup: bool = False) -> dict[str, Any]:
        """One measured control step on ``pv`` (after a history step on ``prev`` when patched)."""
        b, layers = self.bench, self.bench.size.layers
        embeds = b.embeds(pv)  # the oracle's input, made before any patch sees these pixels
        if s.policy is None:
            out, m = self._timed_prefill(pv)
            m["rows_plan"] = [int(embeds.shape[1])] * layers
            m.update(self._oracle_prefill(embeds, m["rows_plan"]))
            m["cache"] = storage_bytes(cache_tensors(compat.output_cache(out) if b.family == "openvla" else None))
            m.update(self._timed_action(pv), rel_flops=1.0, store=0)
            m.update(self._oracle_decode(pv, out))
            m["van_decoder"], m["van_action"], m["van_decode"] = m["decoder"], m["action"], m["decode"]
            return m
        van: dict[str, float] = {}
        if self.paired_vanilla:  # vanilla next to this setting: its ratios are paired in time
            _, van = self._timed_prefill(pv)
            van.update(self._timed_action(pv))
        with jnd_patch.apply(b.model, b.estimator, policy=s.policy, ratio=s.ratio, ranker=s.ranker) as handle:
            capture = PlanCapture(b.decoder, handle)
            if warmup and self.check_rows:
                handle.reset()
                b.prefill(prev)
                rows_seen = observed_rows(b.decoder, lambda: b.prefill(pv))
            handle.reset()
            b.prefill(prev)
            capture.arm()
            out, m = self._timed_prefill(pv)
            capture.remove()
            plan = capture.plan
            m["rows_plan"] = plan.tokens_per_layer(layers)
            m.update(self._oracle_prefill(embeds, m["rows_plan"], plan))  # right after: paired in time
            m["rel_flops"] = handle.last_step.relative_flops
            m["store"] = storage_bytes(store_tensors(handle.state))
            m["store_layers"] = len(handle.state.kv)
            m["cache"] = storage_bytes(cache_tensors(compat.output_cache(out) if b.family == "openvla" else None))
            handle.reset()
            b.prefill(prev)
            m.update(self._timed_action(pv))
        m.update(self._oracle_decode(pv, out))
        if van:
            m["van_decoder"], m["van_action"], m["van_decode"] = van["decoder"], van["action"], van["decode"]
        if warmup and self.check_rows:
            m["rows_seen"] = rows_seen
            check_rows(s, m)
        return m

    def run(self, settings: list[Setting], repeats: int, warmup: int = 1) -> dict[str, dict[str, Any]]:
        """``warmup`` then ``repeats`` steps, settings interleaved within each step; medians."""
        frames = self.bench.frames
        if len(frames) < warmup + repeats + 1:
            raise ValueError(f"need {warmup + repeats + 1} frames, bench has {len(frames)}")
        self.samples = {s.name: [] for s in settings}
        first: dict[str, dict[str, Any]] = {}
        with torch.no_grad():
            for i in range(1, warmup + repeats + 1):
                base: dict[str, Any] = {}
                for s in settings:
                    m = self.step(s, frames[i - 1], frames[i], warmup=i == 1 and warmup > 0)
                    base = base or m  # the vanilla step of this round (settings start with vanilla)
                    m.setdefault("van_decoder", base["van_decoder"])
                    m.setdefault("van_action", base["van_action"])
                    m.setdefault("van_decode", base["van_decode"])
                    if i <= warmup:
                        first[s.name] = m
                    else:
                        self.samples[s.name].append(m)
        return {name: summarize(rows, first.get(name)) for name, rows in self.samples.items()}


def check_rows(s: Setting, m: dict[str, Any]) -> None:
    """The oracle must have run exactly the rows the patched layers computed."""
    seen, plan, ran = m["rows_seen"], m["rows_plan"], m["rows_oracle"]
    if not seen == plan == ran:
        raise AssertionError(f"{s.name}: rows per layer differ: patched layers {seen}, plan {plan}, oracle {ran}")


PAIRED = {  # derived per step (paired in time: vanilla runs right before each setting), median over steps
    "efficiency": lambda m: m["oracle"] / m["decoder"],
    "efficiency_keys": lambda m: m["oracle_keys"] / m["decoder"],
    "cost_prefill": lambda m: m["decoder"] - m["oracle"],
    "cost_code": lambda m: m["decoder"] - m["oracle_keys"],
    "cost_action": lambda m: (m["decoder"] - m["oracle_keys"]) + (m["decode"] - m["oracle_decode"]),
    "cost_action_share": lambda m: ((m["decoder"] - m["oracle_keys"]) + (m["decode"] - m["oracle_decode"]))
    / m["van_action"],
    "prefill_ratio": lambda m: m["decoder"] / m["van_decoder"],
    "oracle_ratio": lambda m: m["oracle"] / m["van_decoder"],
    "action_ratio": lambda m: m["action"] / m["van_action"],
    "decode_ratio": lambda m: m["decode"] / m["van_decode"] if m["van_decode"] else float("nan"),  # OFT: none
}


def summarize(rows: list[dict[str, Any]], warm: dict[str, Any] | None) -> dict[str, Any]:
    """Medians of the numeric fields and of the paired quantities; row counts of the last step."""
    out: dict[str, Any] = {}
    for key, value in rows[0].items():
        if isinstance(value, (int, float)):
            out[key] = statistics.median(r[key] for r in rows)
        else:
            out[key] = rows[-1][key]
    for key, fn in PAIRED.items():
        out[key] = statistics.median(fn(r) for r in rows)
    if warm is not None and "rows_seen" in warm:
        out["rows_seen"] = warm["rows_seen"]
        out["rows_checked"] = True
    return out

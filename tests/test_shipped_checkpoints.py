"""The shipped policies with their shipped estimators under real compression.

``test_policies.py`` checks that each checkpoint loads and that ratio 0 is exact with no estimator and
the random ranker; here each checkpoint gets its own ``jnd-estimator.safetensors``: ``apply`` recognises it
with no layout, ratio 0 is bit-identical for every paradigm, and at a real ratio the compressed path runs
(the output differs from the unpatched model's, the report counts exactly the budget).

Inputs as in a rollout: random camera images through the LIBERO preprocessing (rotate, JPEG, resize,
crop); the second step's images differ from the first's in one small block, so most patches stay stable
and KV reuse has candidates. The output compared is the model's raw one: OFT's (8, 7) chunk; for OpenVLA
the logits of its 7 greedy tokens (the binned action itself can survive a compression unchanged).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import jnd_patch
from jnd_patch.families.loading import load_policy
from jnd_patch.paradigms import PARADIGMS

pytest.importorskip("PIL", reason="the LIBERO preprocessing needs Pillow (pip install 'jnd-patch[libero]')")
from shipped import SHIPPED, all_shipped

from jnd_patch.libero.protocol import preprocess_image  # noqa: E402

FAMILIES = ("oft", "openvla")
pytestmark = pytest.mark.skipif(not all_shipped(),
                                reason="no shipped checkpoints in this checkout")
LAYOUTS = {  # what each family's layout must be: (views, visual tokens, bidirectional, action slots, backbone)
    "oft": (2, 512, True, 56, "openvla_oft"),
    "openvla": (1, 256, False, 0, "openvla"),
}


@pytest.fixture(scope="module", params=FAMILIES)
def shipped(request):
    """(policy, its estimator, instruction, two steps' (images, proprio))."""
    root = SHIPPED[request.param]
    policy = load_policy(str(root))
    estimator = jnd_patch.load_estimator(root / "jnd-estimator.safetensors")
    rng = np.random.default_rng(0)
    raw = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(policy.views)]
    moved = [img.copy() for img in raw]
    moved[0][96:128, 96:128] = (200, 40, 40)  # a small object appears in the primary camera
    proprio = rng.normal(size=8) * 0.1 if policy.uses_proprio else None
    steps = [([preprocess_image(img) for img in images], proprio) for images in (raw, moved)]
    instruction = policy.model.provenance["data"]["instructions"][0]
    return policy, estimator, instruction, steps


def raw_output(policy, instruction: str, images: list[np.ndarray], proprio) -> torch.Tensor:
    """One control step's raw output: OFT's (8, 7) chunk, OpenVLA's (7, vocab) logits of its greedy decode."""
    inputs = policy.inputs_fn(images, instruction, proprio)
    if policy.family == "oft":
        return torch.from_numpy(policy.predictor(inputs))
    return policy.model.predict_action_tokens(inputs["input_ids"], inputs["pixel_values"])[1]


def test_apply_recognises_the_shipped_checkpoint_and_its_estimator_without_a_layout(shipped):
    policy, estimator, _, _ = shipped
    views, num_visual, bidirectional, slots, backbone = LAYOUTS[policy.family]
    with jnd_patch.apply(policy.model, estimator, policy="budgeted", ratio=0.875) as handle:
        layout = handle.layout
        assert (layout.views, layout.num_visual, layout.bidirectional, layout.action_slots, layout.backbone) == (
            views, num_visual, bidirectional, slots, backbone)
        assert layout.start == 1 and layout == policy.layout
        assert handle.estimator.config.views == views and handle.estimator.config.backbone == backbone
        assert handle.estimator.config.dim == policy.model.config.hidden_size


@pytest.mark.parametrize("paradigm", sorted(PARADIGMS))
def test_ratio_zero_is_bit_identical_for_every_paradigm(shipped, paradigm):
    """Two steps of an episode (the second frame changed): ``policy.predict`` and the raw output equal the
    unpatched model's bit for bit, and the report says the original forward ran."""
    policy, estimator, instruction, steps = shipped
    before = [(policy.predict(images, instruction, proprio), raw_output(policy, instruction, images, proprio))
              for images, proprio in steps]
    with jnd_patch.apply(policy.model, estimator, policy=paradigm, ratio=0.0) as handle:
        for (images, proprio), (actions, raw) in zip(steps, before, strict=True):
            np.testing.assert_array_equal(policy.predict(images, instruction, proprio), actions)
            assert torch.equal(raw_output(policy, instruction, images, proprio), raw)
            assert handle.last_step.note == "ratio 0: original forward" and handle.last_step.achieved_ratio == 0.0


@pytest.mark.parametrize(("paradigm", "ratio"), [("budgeted", 0.875), ("strict_guarded", 0.6)])
def test_the_compressed_path_runs_and_counts_exactly_the_budget(shipped, paradigm, ratio):
    """Step 1 runs in full (no previous step) and equals the unpatched output; step 2 compresses exactly
    round(ratio * N) of the N visual tokens (pruned before layer 3, or reused at the deepest controlled
    layer) and its output is not the unpatched one, while ``handle.disabled()`` still gives that one."""
    policy, estimator, instruction, steps = shipped
    n = LAYOUTS[policy.family][1]
    budget = round(ratio * n)
    vanilla = [raw_output(policy, instruction, images, proprio) for images, proprio in steps]
    with jnd_patch.apply(policy.model, estimator, policy=paradigm, ratio=ratio) as handle:
        first = raw_output(policy, instruction, *steps[0])
        report = handle.last_step
        assert "full computation (no previous step)" in report.note and report.achieved_ratio == 0.0
        assert torch.equal(first, vanilla[0])
        second = raw_output(policy, instruction, *steps[1])
        report = handle.last_step
        with handle.disabled():
            assert torch.equal(raw_output(policy, instruction, *steps[1]), vanilla[1])
    assert bool(torch.isfinite(second).all()) and not torch.equal(second, vanilla[1])
    assert report.compressible == n and report.achieved_ratio == pytest.approx(budget / n)
    assert report.selected.numel() == budget and report.relative_flops < 1.0
    assert not torch.isin(report.selected, report.guard).any()
    if paradigm == "budgeted":
        assert report.pruned == budget and not any(report.reused.values())
    else:
        assert report.pruned == 0 and max(report.reused.values()) == budget
        assert 0 < report.candidates < n  # the changed block is seen, most patches are stable: reuse has candidates
        assert report.fallback == budget - min(report.candidates, budget)

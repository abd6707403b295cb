"""Copies of a patched model: ``copy.deepcopy``, ``pickle`` and ``torch.save`` give the original,
unpatched model (its own forwards, no hooks, no handle), at any submodule; the handle itself cannot
be copied or pickled; the patched model keeps working and ``remove()`` still restores it exactly."""

import copy
import io
import pickle

import pytest
import torch

import jnd_patch
from jnd_patch import JNDPatchError
from jnd_patch.families.architectures import SmallOFT, SmallOpenVLA
from jnd_patch.testing import random_proprio


def run(vla, ids, pv):
    return vla.predict_action_tokens(ids, pv)


def _hooks(module: torch.nn.Module) -> list[tuple[int, int]]:
    return [(len(m._forward_pre_hooks), len(m._forward_hooks)) for m in module.modules()]


def _instance_attrs(module: torch.nn.Module) -> list[set[str]]:
    return [set(m.__dict__) for m in module.modules()]


def _torch_round_trip(model):
    buffer = io.BytesIO()
    torch.save(model, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)


COPIES = {
    "deepcopy": copy.deepcopy,
    "pickle": lambda m: pickle.loads(pickle.dumps(m)),
    "torch.save": _torch_round_trip,
}


@pytest.mark.parametrize("how", sorted(COPIES))
@pytest.mark.parametrize("policy", ["strict_guarded", "budgeted"])
def test_a_copy_of_a_patched_model_is_the_unpatched_model(ids, frames, estimator, how, policy):
    vla = SmallOpenVLA(seed=0)
    pristine = SmallOpenVLA(seed=0)
    attrs, hooks = _instance_attrs(pristine), _hooks(pristine)
    ref = [run(pristine, ids, pv)[1] for pv in frames[:2]]
    handle = jnd_patch.apply(vla, estimator, policy=policy, ratio=0.6)
    run(vla, ids, frames[0])
    twin = COPIES[how](vla)
    assert _instance_attrs(twin) == attrs and _hooks(twin) == hooks  # no forward, hook or guard of ours
    assert all(torch.equal(run(twin, ids, pv)[1], r) for pv, r in zip(frames[:2], ref, strict=True))
    before = handle.state.step
    with torch.no_grad():
        for p in twin.language_model.parameters():
            p.mul_(1.5)
    assert not torch.allclose(run(twin, ids, frames[0])[1], ref[0])  # the copy computes with its own weights
    assert handle.state.step == before  # and never drives the original's patch
    with pytest.raises(JNDPatchError, match="not applied"):
        jnd_patch.remove(twin)
    jnd_patch.apply(twin, estimator, policy=policy, ratio=0.6).remove()  # a copy can be patched on its own
    run(vla, ids, frames[1])
    assert handle.state.step == before + 1 and handle.last_step.step == before
    handle.remove()
    assert _instance_attrs(vla) == attrs and _hooks(vla) == hooks
    assert torch.equal(run(vla, ids, frames[0])[1], ref[0])


def test_a_copied_submodule_is_unpatched_and_independent(ids, frames, estimator):
    vla = SmallOpenVLA(seed=0)
    with jnd_patch.apply(vla, estimator, ratio=0.6):
        lm = copy.deepcopy(vla.language_model)
        layer = copy.deepcopy(vla.language_model.model.layers[3])
    for module in (lm, layer):
        assert all("forward" not in m.__dict__ and "__deepcopy__" not in m.__dict__ for m in module.modules())
    assert all(not m._forward_pre_hooks and not m._forward_hooks for m in lm.modules())


def test_a_copy_of_a_patched_oft_model_is_unpatched(ids, est2_oft):
    oft = SmallOFT(seed=0)
    pv, proprio = torch.randn(1, 12, 224, 224) * 0.5, random_proprio(0)
    ref = oft.action_chunk(ids, pv, proprio)
    with jnd_patch.apply(oft, est2_oft, ratio=0.6):
        oft.action_chunk(ids, pv, proprio)
        twin = copy.deepcopy(oft)
    assert torch.equal(twin.action_chunk(ids, pv, proprio), ref)
    assert all("forward" not in m.__dict__ for m in twin.modules())


@pytest.fixture
def est2_oft():
    torch.manual_seed(2)
    cfg = jnd_patch.EstimatorConfig(dim=64, reduction=8, views=2, backbone="openvla_oft")
    return jnd_patch.JNDEstimator(cfg).eval()


def test_the_handle_itself_cannot_be_copied_or_pickled(vla, estimator):
    with jnd_patch.apply(vla, estimator) as handle:
        with pytest.raises(JNDPatchError, match="a PatchHandle cannot be copied"):
            copy.deepcopy(handle)
        with pytest.raises(JNDPatchError, match="a PatchHandle cannot be pickled"):
            pickle.dumps(handle)


def test_remove_restores_the_rest_when_something_else_deleted_a_patched_forward(ids, frames, estimator):
    """A forward of ours deleted by another tool after apply: remove() still restores every other
    module, unregisters the handle, and then names what it could not restore. Make ``undo`` in
    ``Attachments.remove`` re-raise (the loop it had) to see this fail with the rest left patched."""
    vla, pristine = SmallOpenVLA(seed=0), SmallOpenVLA(seed=0)
    attrs = _instance_attrs(pristine)
    ref = run(pristine, ids, frames[0])[1]
    handle = jnd_patch.apply(vla, estimator, policy="budgeted", ratio=0.5)
    run(vla, ids, frames[0])
    touched = [t.module for t in handle._attached._touched.values() if "forward" in t.module.__dict__]
    assert len(touched) > 2
    del touched[-1].forward  # the last one installed is undone first: a loop that stopped there leaves the rest
    with pytest.raises(JNDPatchError, match=r"could not be restored: .*forward"):
        handle.remove()
    assert _instance_attrs(vla) == attrs and _hooks(vla) == _hooks(pristine)
    assert torch.equal(run(vla, ids, frames[0])[1], ref)
    with jnd_patch.apply(vla, estimator, policy="budgeted", ratio=0.5):  # no stale registration
        run(vla, ids, frames[0])

"""Options are owned by whom they configure: each paradigm's ``Options`` dataclass and each ranker's
fields. ``PatchSettings`` refuses an option that the chosen paradigm and ranker do not read, naming who
reads it, and takes every option they read; defaults pass everywhere (blanket callers)."""

import dataclasses
import re

import numpy as np
import pytest

from jnd_patch import SettingsError
from jnd_patch.paradigms import PARADIGMS, ParadigmOptions
from jnd_patch.rankers import RANKERS, VLAPrunerRanker
from jnd_patch.settings import COMMON, PatchSettings

SAMPLES = {  # per option: a valid value other than its default
    "scale_layers": False, "layers": (2, 6), "attn_layer": 14, "schedule": "uniform", "growth": 0.5, "tau": 0.99,
    "k_stable": 100, "k_protect": 100, "guard_fraction": 0.2, "margin": 0.5, "prune_layer": 4,
    "prune_first_step": True, "per_view_budget": True, "pruner_window": 2, "pruner_decay": 0.5,
}


def _paradigm_reads(policy: str) -> set[str]:
    return {f.name for f in dataclasses.fields(PARADIGMS[policy].Options)}


def _ranker_options() -> set[str]:
    return {name for cls in RANKERS.values() for name in cls.option_names()}


def _readers(name: str) -> tuple[str, str]:
    """(kind, "'a' / 'b'"): the paradigms or the rankers that read ``name``."""
    if name in _ranker_options():
        return "ranker", " / ".join(repr(r) for r, cls in RANKERS.items() if name in cls.option_names())
    return "policy", " / ".join(repr(p) for p in PARADIGMS if name in _paradigm_reads(p))


def _accepted_rankers(policy: str) -> list[str]:
    out = []
    for ranker in RANKERS:
        try:
            PatchSettings(policy=policy, ranker=ranker)
        except SettingsError:
            continue
        out.append(ranker)
    return out


def test_every_option_has_one_owner_kind_and_a_sample():
    """A new option gets a sample here; no name is both a paradigm's and a ranker's."""
    paradigm_options = {n for p in PARADIGMS for n in _paradigm_reads(p)}
    assert set(PatchSettings.option_names()) == set(COMMON) | set(SAMPLES)
    assert paradigm_options | _ranker_options() == set(SAMPLES)
    assert not paradigm_options & _ranker_options()
    assert all(issubclass(cls.Options, ParadigmOptions) for cls in PARADIGMS.values())
    for policy in PARADIGMS:
        defaults = PARADIGMS[policy].Options()
        assert all(getattr(defaults, n) != SAMPLES[n] for n in _paradigm_reads(policy))


@pytest.mark.parametrize("policy", list(PARADIGMS))
def test_a_paradigm_takes_the_options_it_reads_and_refuses_the_others_by_name(policy):
    reads = _paradigm_reads(policy)
    for name, value in SAMPLES.items():
        if name in reads:
            assert getattr(PatchSettings(policy=policy, **{name: value}).options, name) == value
            continue
        kind, who = _readers(name)
        message = (f"{name} is read by {kind} {who}, not by policy {policy!r} with ranker 'jnd'; remove {name} or "
                   f"choose {kind}={who}")
        with pytest.raises(SettingsError, match=f"^{re.escape(message)}$"):
            PatchSettings(policy=policy, **{name: value})


@pytest.mark.parametrize("policy", list(PARADIGMS))
def test_defaults_and_seed_are_accepted_everywhere(policy):
    """Blanket callers (``libero.run`` passes ``seed`` and its --option items) are refused only for a
    value that means something elsewhere."""
    defaults = {}
    for cls in PARADIGMS.values():
        defaults |= {f.name: f.default for f in dataclasses.fields(cls.Options)}
    for cls in RANKERS.values():
        defaults |= {f.name: f.default for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
    defaults["layers"] = list(defaults["layers"])  # checked, then compared: a list is the same layers
    for ranker in _accepted_rankers(policy):
        settings = PatchSettings(policy=policy, ranker=ranker, seed=np.int64(5), **defaults)
        assert settings.seed == 5 and settings.options == PARADIGMS[policy].Options()


@pytest.mark.parametrize("ranker", sorted(RANKERS))
def test_a_ranker_carries_its_own_options_and_refuses_the_others(ranker):
    cls = RANKERS[ranker]
    for name in _ranker_options():
        if name in cls.option_names():
            assert getattr(PatchSettings(ranker=ranker, **{name: SAMPLES[name]}).ranker, name) == SAMPLES[name]
        else:
            with pytest.raises(SettingsError, match=rf"^{name} is read by ranker .*, not by policy 'strict_guarded' "
                                                    rf"with ranker {ranker!r}; remove {name} or choose ranker="):
                PatchSettings(ranker=ranker, **{name: SAMPLES[name]})


def test_a_ranker_instance_keeps_its_options():
    own = VLAPrunerRanker(pruner_window=2)
    assert PatchSettings(ranker=own).ranker is own
    assert PatchSettings(ranker=own, pruner_window=2).ranker is own  # the same: nothing to resolve
    with pytest.raises(SettingsError, match=r"pruner_window: the ranker instance passed carries its own options"):
        PatchSettings(ranker=own, pruner_window=5)
    assert PatchSettings(ranker="vla_pruner", pruner_window=2, pruner_decay=0.5).ranker == VLAPrunerRanker(2, 0.5)


def test_every_refused_option_is_named_and_a_wrong_value_is_a_wrong_value_first():
    with pytest.raises(SettingsError, match=r"^margin is read .*; prune_layer is read by policy 'budgeted'"):
        PatchSettings(policy="soft", margin=2.0, prune_layer=5)
    with pytest.raises(SettingsError, match=r"prune_layer must be an integer, got 3.5 \(float\)"):
        PatchSettings(policy="soft", prune_layer=3.5)  # the type first, whoever reads it
    with pytest.raises(SettingsError, match=r"unknown option\(s\) \['tua'\]; see jnd_patch.PatchSettings"):
        PatchSettings(tua=0.9)


def test_options_are_frozen_and_checked_by_their_owner():
    options = PARADIGMS["budgeted"].Options(prune_layer=np.int64(4), k_stable=np.int32(9))
    assert options.prune_layer == 4 and type(options.prune_layer) is int and type(options.k_stable) is int
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.prune_layer = 5
    with pytest.raises(SettingsError, match=r"pruner_window must be in 1..inf, got 0"):
        VLAPrunerRanker(pruner_window=0)


def test_settings_compare_and_hash_by_value():
    """Rankers are values: equal settings are equal (and hash alike), also after a deep copy."""
    import copy

    from jnd_patch import PatchSettings

    a, b = PatchSettings(policy="budgeted", ratio=0.5), PatchSettings(policy="budgeted", ratio=0.5)
    assert a == b and hash(a) == hash(b) and copy.deepcopy(a) == a
    assert PatchSettings(ranker="vla_pruner", policy="budgeted", ratio=0.5, pruner_window=4) != PatchSettings(
        ranker="vla_pruner", policy="budgeted", ratio=0.5)
    assert PatchSettings(ranker="random") != PatchSettings(ranker="jnd")


"""``PatchSettings``: the options of ``jnd_patch.apply``, each read by whoever it configures, checked before
any model is seen.

Owners: the chosen paradigm (its ``Options`` dataclass, ``jnd_patch.paradigms``), the ranker (the
fields of a registered ranker's dataclass, ``jnd_patch.rankers``), and the settings themselves for
what every setting reads. An option that neither the chosen paradigm nor the ranker reads is refused,
naming who would read it, unless it is at its default (so callers may pass defaults blanket-style).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .errors import SettingsError, check_int, check_str
from .paradigms import PARADIGMS, BudgetedPruning, Paradigm, ParadigmOptions
from .paradigms.base import as_tuple
from .rankers import RANKERS, Ranker

COMMON = ("policy", "ratio", "ranker", "compress_views", "seed")  # read by every setting


@dataclass(frozen=True, init=False)
class PatchSettings:
    """Compression options: the common ones here, the rest owned by the paradigm and the ranker.

    Common: ``policy`` (a ``jnd_patch.paradigms.PARADIGMS`` name), ``ratio`` (the fraction of
    visual tokens compressed; ``jnd_threshold``: its cap, 1 = none), ``ranker`` (a registered name,
    built with its options, or a ``Ranker`` instance of the caller's own, carrying its own),
    ``compress_views`` (view indices that may be compressed, e.g. ``(0,)`` = primary only; None =
    all) and ``seed`` (the seeded random orders; ``handle.reset(seed)`` restarts them).
    Every other keyword is a field of ``PARADIGMS[policy].Options`` (layer indices are for a
    32-layer backbone, scaled otherwise) or of the ranker (``VLAPrunerRanker``: ``pruner_window``,
    ``pruner_decay``); ``option_names()`` lists them all.
    """

    policy: str
    ratio: float
    ranker: Ranker
    compress_views: tuple[int, ...] | None
    seed: int
    options: ParadigmOptions  # the paradigm's own, an instance of ``PARADIGMS[policy].Options``

    def __init__(self, policy: str = "strict_guarded", ratio: float = 0.6, ranker: str | Ranker = "jnd", *,
                 compress_views: Any = None, seed: int = 0, **options: Any) -> None:
        """Every option typed and in range, numbers stored as plain Python ints / floats; irrelevant ones refused."""
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        check_str("policy", policy, tuple(PARADIGMS))  # read at call time: a paradigm added later counts
        paradigm = PARADIGMS[policy]
        if not isinstance(ranker, Ranker):  # an instance is the user's own ranker
            check_str("ranker", ranker, tuple(RANKERS))
        ranker_class = type(ranker) if isinstance(ranker, Ranker) else RANKERS[ranker]
        unknown = sorted(set(options) - set(self.option_names()) - set(ranker_class.option_names()))
        if unknown:
            raise SettingsError(f"unknown option(s) {unknown}; see jnd_patch.PatchSettings")
        put("policy", policy)
        put("ratio", paradigm.check_ratio(ratio))
        paradigm.check_ranker_role(ranker_class.name)
        own = _field_names(paradigm.Options)
        put("options", paradigm.Options(**{k: v for k, v in options.items() if k in own}))
        put("ranker", _ranker(ranker, ranker_class, {k: v for k, v in options.items()
                                                      if k in ranker_class.option_names()}))
        foreign = {k: v for k, v in options.items() if k not in own and k not in ranker_class.option_names()}
        refused = [k for k, v in foreign.items() if not _at_default(k, v, self.options.scale_layers)]
        if refused:
            raise SettingsError("; ".join(_not_read(k, policy, ranker_class.name) for k in refused))
        if compress_views is not None:
            views = as_tuple("compress_views", compress_views)
            compress_views = tuple(sorted({check_int("compress_views", v, 0) for v in views}))
            if not compress_views:
                raise SettingsError("compress_views must name at least one view (or be None for all)")
        put("compress_views", compress_views)
        put("seed", check_int("seed", seed))

    @classmethod
    def option_names(cls) -> tuple[str, ...]:
        """Every keyword ``PatchSettings`` takes: the common ones, every paradigm's and every registered ranker's."""
        names = [*COMMON, *(n for p in PARADIGMS.values() for n in _field_names(p.Options)),
                 *(n for r in RANKERS.values() for n in r.option_names())]
        return tuple(dict.fromkeys(names))

    @property
    def paradigm(self) -> type[Paradigm]:
        return PARADIGMS[self.policy]

    @property
    def pruning(self) -> bool:
        return issubclass(self.paradigm, BudgetedPruning)


def _field_names(options: type[ParadigmOptions]) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(options))


def _ranker(ranker: str | Ranker, ranker_class: type[Ranker], given: dict[str, Any]) -> Ranker:
    """A name -> its class built with ``given``; an instance -> itself, refused if ``given`` would change it."""
    if not isinstance(ranker, Ranker):
        return ranker_class(**given)
    if given and dataclasses.replace(ranker, **given) != ranker:
        names = ", ".join(sorted(given))
        raise SettingsError(f"{names}: the ranker instance passed carries its own options; set them on it "
                            f"({ranker_class.__name__}({', '.join(f'{k}=...' for k in sorted(given))})) or pass "
                            f"ranker={ranker_class.name!r} with them")
    return ranker


def _owners(name: str) -> list[tuple[str, str, Any]]:
    """(kind, name, constructor) of every paradigm's options and registered ranker that reads ``name``."""
    return ([("policy", p, cls.Options) for p, cls in PARADIGMS.items() if name in _field_names(cls.Options)]
            + [("ranker", r, cls) for r, cls in RANKERS.items() if name in cls.option_names()])


def _checked(name: str, *value: Any, scale_layers: bool = True) -> Any:
    """``value`` (none: the default) as the first owner of ``name`` checks and stores it; a wrong one is refused."""
    _, _, make = _owners(name)[0]
    context = {"scale_layers": scale_layers} if issubclass(make, ParadigmOptions) else {}
    return getattr(make(**context, **({name: value[0]} if value else {})), name)


def _at_default(name: str, value: Any, scale_layers: bool) -> bool:
    """Whether ``value``, checked by the first owner of ``name``, is its default."""
    return _checked(name, value, scale_layers=scale_layers) == _checked(name, scale_layers=scale_layers)


def canonical_options(options: dict[str, Any]) -> dict[str, Any]:
    """Each option as its first owner checks and stores it (``margin=1`` -> 1.0, ``compress_views=[1, 0]``
    -> ``(0, 1)``), whatever the setting: one spelling per value, e.g. for a record key. Refuses what
    no one reads or a bad value, as ``PatchSettings`` does."""
    unknown = sorted(set(options) - set(PatchSettings.option_names()))
    if unknown:
        raise SettingsError(f"unknown option(s) {unknown}; see jnd_patch.PatchSettings")
    return {name: getattr(PatchSettings(**{name: value}), name) if name in COMMON else _checked(name, value)
            for name, value in sorted(options.items())}


def _not_read(name: str, policy: str, ranker: str) -> str:
    readers = {}
    for kind, who, _ in _owners(name):
        readers.setdefault(kind, []).append(repr(who))
    said = " and ".join(f"{kind} {' / '.join(who)}" for kind, who in readers.items())
    fix = " or ".join(f"{kind}={' / '.join(who)}" for kind, who in readers.items())
    return f"{name} is read by {said}, not by policy {policy!r} with ranker {ranker!r}; remove {name} or choose {fix}"

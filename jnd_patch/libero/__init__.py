"""LIBERO rollouts with the public evaluation protocol and the paper's metrics.

Importable without the simulator: LIBERO (``pip install 'jnd-patch[libero]'``) is imported only
when a task's environment is first needed. Importing a constant (``libero.protocol``,
``libero.hdf5``) never loads the rollout driver: the names below load their module on first use.
"""

from importlib import import_module
from typing import Any

_WHERE = {
    "LiberoTask": "env", "load_tasks": "env", "with_demo_states": "env",
    "SUITES": "protocol", "postprocess_gripper": "protocol", "preprocess_image": "protocol", "suite_spec": "protocol",
    "EpisodeResult": "episode", "Observation": "episode", "run_episode": "episode",
    "RolloutConfig": "config", "Setting": "config", "merge_results": "run", "run_rollouts": "run",
}


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f".{_WHERE[name]}", __name__), name)


__all__ = sorted(_WHERE)

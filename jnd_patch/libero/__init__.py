"""LIBERO rollouts with the public evaluation protocol and the paper's metrics.

Importable without the simulator: LIBERO (``pip install 'jnd-patch[libero]'``) is imported only
when a task's environment is first needed.
"""

from .env import LiberoTask, load_tasks
from .protocol import SUITES, postprocess_gripper, preprocess_image, suite_spec
from .run import EpisodeResult, Observation, RolloutConfig, Setting, merge_results, run_episode, run_rollouts

__all__ = [
    "SUITES",
    "EpisodeResult",
    "LiberoTask",
    "Observation",
    "RolloutConfig",
    "Setting",
    "load_tasks",
    "merge_results",
    "postprocess_gripper",
    "preprocess_image",
    "run_episode",
    "run_rollouts",
    "suite_spec",
]

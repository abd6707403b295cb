"""Action-JND estimators: architecture, scores and the safetensors file format."""

from .io import load_estimator, save_estimator
from .model import EstimatorConfig, JNDEstimator, token_scores

__all__ = ["EstimatorConfig", "JNDEstimator", "load_estimator", "save_estimator", "token_scores"]

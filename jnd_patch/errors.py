"""Errors raised by jnd-patch; each message names the problem and the fix."""


class JNDPatchError(ValueError):
    """A model, estimator or argument that jnd-patch cannot work with."""


class EstimatorFileError(JNDPatchError):
    """An estimator file that is missing, corrupt or not a jnd-patch estimator."""


class UnsupportedModelError(JNDPatchError):
    """An architecture, layout or transformers version that jnd-patch does not support."""

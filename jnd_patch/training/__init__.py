"""Estimator training (``pip install 'jnd-patch[train]'``): objective, observation shards, collection, trainer.

This part sits above the core, the adapters, the tiny stand-ins and ``jnd_patch.libero``, and
may import any of them; nothing in the core imports it. Commands:
``python -m jnd_patch.training.collect`` (LIBERO rollouts -> observation shards) and
``python -m jnd_patch.training.train`` (``jnd-patch-train``; shards -> estimator checkpoint).
"""

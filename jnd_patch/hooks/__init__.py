"""Monkey-patching hooks: forward replacement, the reuse forwards and version glue."""

"""The defaults of the world model's functions that ``sb3-wm`` shows in its help, importable without torch."""

INIT_SEED = 0
"""Seed of :func:`~sb3_worldmodel.models.world_model.init_world_model`'s random initialisation (``sb3-wm init-wm``)."""

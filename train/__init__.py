"""Presets, experiments and agent settings (YAML), installed as ``sb3_worldmodel.train``."""

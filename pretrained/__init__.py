"""The shipped world models and agents (``pretrained:NAME``), installed as ``sb3_worldmodel.pretrained``."""

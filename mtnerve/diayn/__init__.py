"""DIAYN: skills learned without a reward, on top of the SAC learner (mtnerve/diayn/skills.py)."""

from mtnerve.diayn.skills import Discriminator, one_hot, prior_columns, pseudo_reward, skill_features

__all__ = ["Discriminator", "one_hot", "prior_columns", "pseudo_reward", "skill_features"]

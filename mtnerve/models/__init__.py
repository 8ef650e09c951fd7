"""Policy/value models behind one interface (:class:`Policy`), chosen by :class:`ModelConfig`."""

from __future__ import annotations

from collections.abc import Sequence

from mtnerve.models.base import Body, Policy, PolicyOutput, gaussian_entropy, gaussian_log_prob
from mtnerve.models.config import MODEL_KINDS, ModelConfig
from mtnerve.models.mlp import MLPAggregation, MLPPolicy, MLPSharing
from mtnerve.models.nervenet import NerveNet, TreeNet
from mtnerve.models.transformer import NodeTransformer
from mtnerve.morphology import Morphology

MODEL_CLASSES: dict[str, type[Policy]] = {
    "nervenet": NerveNet,
    "treenet": TreeNet,
    "transformer": NodeTransformer,
    "mlp": MLPPolicy,
    "mlp_sharing": MLPSharing,
    "mlp_aggregation": MLPAggregation,
}


def build_model(cfg: ModelConfig, morphologies: Sequence[Morphology], conditions: int = 0) -> Policy:
    """The model ``cfg.kind`` over the training bodies ``morphologies`` (task ``i`` = ``morphologies[i]``);
    ``conditions``: the width of a code given with every sample (graph models only: DIAYN's skill)."""
    if cfg.kind not in MODEL_CLASSES:
        raise ValueError(f"ModelConfig.kind must be one of {MODEL_KINDS}, got {cfg.kind!r}")
    if conditions:
        return MODEL_CLASSES[cfg.kind](cfg, list(morphologies), conditions=conditions)
    return MODEL_CLASSES[cfg.kind](cfg, list(morphologies))


__all__ = [
    "Body", "MODEL_CLASSES", "MODEL_KINDS", "MLPAggregation", "MLPPolicy", "MLPSharing", "ModelConfig",
    "NerveNet", "NodeTransformer", "Policy", "PolicyOutput", "TreeNet", "build_model", "gaussian_entropy",
    "gaussian_log_prob",
]  # fmt: skip

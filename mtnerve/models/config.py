"""Typed configuration of every policy/value model (NerveNet, its variants, the transformer, and the baselines)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

MODEL_KINDS = ("nervenet", "treenet", "transformer", "mlp", "mlp_sharing", "mlp_aggregation")
# The allowed values of the graph models' options (the config's checks and the models' share them).
MODEL_CHOICES = {
    "message": ("mlp", "attention"),
    "aggregation": ("mean", "sum", "max"),
    "update": ("gru", "mlp"),
    "output": ("shared", "per_stem"),
    "log_std": ("shared", "per_stem", "state"),
    "value": ("mlp", "gnn", "shared"),
    "value_readout": ("root", "pool"),
    "attention_bias": ("hops", "mix"),
}
LAYER_LISTS = ("message_layers", "input_layers", "output_layers", "value_layers", "mlp_layers")
MLP_KINDS = ("mlp", "mlp_sharing", "mlp_aggregation")
# What the graph models read and the MLP baselines do not (their value networks use mlp_layers).
GRAPH_OPTIONS = ("hidden", "propagation_steps", "message", "message_layers", "aggregation", "update", "input_layers",
                 "output", "output_layers", "log_std", "value", "value_readout", "value_layers", "body_nodes",
                 "role_embedding", "attention_layers", "attention_heads", "attention_ff", "attention_bias",
                 "max_hops")  # fmt: skip
# What only message passing reads (NerveNet, TreeNet), and what only the transformer reads.
MESSAGE_PASSING_OPTIONS = ("propagation_steps", "message", "message_layers", "aggregation", "update")
TRANSFORMER_OPTIONS = ("attention_layers", "attention_heads", "attention_ff", "attention_bias", "max_hops")


@dataclass
class ModelConfig:
    """Which model, and its sizes. Defaults are NerveNet's (paper Table 4 and its code).

    kind: "nervenet" (GNN on the kinematic tree), "treenet" (the same GNN on a star graph, one step),
        "transformer" (one token per node of the body's graph, self-attention over all of them with a
        bias from the body's tree, NerveNet's inputs, output and value around it), "mlp" (one 64-64 MLP per body), "mlp_sharing" (per-body input/output layers, shared hidden
        layers), "mlp_aggregation" (per-element 1×h input vectors summed, shared above).
    hidden: node state size d of the GNN (the token width of the transformer); hidden width of the MLPs is
        ``mlp_layers``.
    propagation_steps: T rounds of message passing (treenet uses 1).
    message: "mlp" (tanh MLP per edge type) or "attention" (a single-head graph-attention layer per edge
        type, GAT-style; its softmax-weighted sum replaces ``aggregation``, which it ignores).
    message_layers: hidden sizes of each message MLP before its output of size d ([] = one linear + tanh).
    aggregation: "mean", "sum" or "max" over the incoming messages of each edge type (0 where a node has
        none); the per-edge-type results arriving at a node are then summed.
    update: "gru" (a GRU cell per node type) or "mlp".
    input_layers: hidden sizes of the per-node-type input MLP before the state of size d.
    output: "shared" (one output MLP for every joint) or "per_stem" (one per joint name stem seen in the
        training bodies; a body with another stem is refused with a clear error).
    output_layers: hidden sizes of the output MLP.
    log_std: "shared" (one scalar for all joints) or "per_stem" (one per joint stem), state-independent
        (PPO's); or "state" (SAC's actor): the output network gives each joint its mean and its log std.
    init_log_std: initial value of the log std (of "shared" and "per_stem").
    value: "mlp" (an MLP per task on the flat observation, NerveNet-MLP; no value for an unseen body),
        "gnn" (a separate GNN read out at the root, NerveNet-2; for the transformer a separate transformer)
        or "shared" (the policy GNN, or transformer, read out at the root, NerveNet-1). The MLP baselines
        always use their own value networks.
    value_readout: "root" (the root's final state) or "pool" (mean of each node type's states, concatenated);
        used by value "gnn" and "shared".
    value_layers: hidden sizes of the value MLP (or of the value readout MLP).
    mlp_layers: hidden sizes of the MLP baselines.
    body_nodes: build the graphs with body nodes as well as joint nodes (a Morphology read without them is
        re-read from its MJCF source; the observation layout is the same).
    role_embedding: give every joint node a learned embedding of its kind (its name stem: hip, ankle, ...)
        beside its observation, as the original NerveNet does: a joint's initial state is half the input
        model's output, half its stem's embedding. A body with a stem the training bodies lacked is
        refused with a clear error.
    attention_layers: pre-norm encoder layers of the transformer.
    attention_heads: attention heads of each transformer layer; ``hidden`` must be a multiple of it.
    attention_ff: width of the feed-forward network inside each transformer layer.
    attention_bias: how the body's structure enters the transformer's attention: "hops" (every layer adds
        a learned scalar per head for the pair of nodes: itself, key is the query's parent, key is its child,
        or their tree distance 2, 3, ... up to ``max_hops``, farther pairs sharing the last) or "mix" (the
        Body Transformer's: layers 1, 3, ... attend only to the node itself and its tree neighbours, layers
        2, 4, ... to every node, with no learned bias).
    max_hops: the tree distance from which pairs of nodes share one attention bias (at least 2), under
        attention_bias "hops".
    """

    kind: str = "nervenet"
    hidden: int = 64
    propagation_steps: int = 4
    message: str = "mlp"
    message_layers: list[int] = field(default_factory=list)
    aggregation: str = "mean"
    update: str = "gru"
    input_layers: list[int] = field(default_factory=list)
    output: str = "shared"
    output_layers: list[int] = field(default_factory=lambda: [64])
    log_std: str = "shared"
    init_log_std: float = 0.0
    value: str = "mlp"
    value_readout: str = "root"
    value_layers: list[int] = field(default_factory=lambda: [64, 64])
    mlp_layers: list[int] = field(default_factory=lambda: [64, 64])
    body_nodes: bool = False
    role_embedding: bool = False
    attention_layers: int = 3
    attention_heads: int = 2
    attention_ff: int = 128
    attention_bias: str = "hops"
    max_hops: int = 4


def ignored_options(cfg: ModelConfig) -> list[str]:
    """The options ``cfg`` sets away from their defaults that its model does not read (``hidden`` of an
    MLP baseline, TreeNet's ``propagation_steps``, ``value_readout`` under ``value="mlp"``, ...): a
    config that changes one of them trains the same model as without it."""
    default = ModelConfig()
    changed = {f.name for f in fields(ModelConfig) if getattr(cfg, f.name) != getattr(default, f.name)}
    if cfg.kind in MLP_KINDS:
        unused = set(GRAPH_OPTIONS)
    else:
        unused = {"mlp_layers"}
        if cfg.kind == "transformer":
            unused |= set(MESSAGE_PASSING_OPTIONS)
            if cfg.attention_bias != "hops":  # the mix variant has masks, not a learned bias per distance
                unused.add("max_hops")
        else:
            unused |= set(TRANSFORMER_OPTIONS)
        if cfg.kind == "treenet" and cfg.propagation_steps != 1:  # TreeNet runs one step (its configs say 1)
            unused.add("propagation_steps")
        if cfg.value not in ("gnn", "shared"):
            unused.add("value_readout")
        if cfg.message == "attention":  # one attention layer per edge type: no message MLP, its own weighting
            unused |= {"aggregation", "message_layers"}
        if cfg.log_std == "state":  # the output network gives the log std; there is no parameter to start
            unused.add("init_log_std")
    return sorted(changed & unused)

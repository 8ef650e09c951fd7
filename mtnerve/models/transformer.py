"""A transformer over the body's nodes (``model.kind: transformer``): one token per node of the morphology
graph, self-attention among all of a body's tokens, and the body's tree as a bias on that attention.

The successors of message passing (AMORPHEUS, SWAT, MetaMorph, the Body Transformer; see the anchors)
replace NerveNet's T hops of messages by attention, so every joint reads every other in one layer. What
is new here is only the network from node features to final node states; everything around it is
NerveNet's, reused by subclassing :class:`~mtnerve.models.nervenet.NerveNet` and replacing its
``_network``: the graph batch of mixed bodies and its observation layout (one row per node, the node's
features gathered from the flat observation), the per-node-type input networks and the optional role
embedding (:class:`~mtnerve.models.nervenet.NodeInputs`), the shared output network per joint token, the
log-std options (``shared``, ``per_stem``, ``state``), the value options (``mlp`` on the raw observation by
default; ``gnn`` is a separate transformer here, ``shared`` reads the policy's tokens) and the per-task
parameters that ``--init-from`` maps by body. So a transformer run differs from a NerveNet run in the
propagation alone, which is what a comparison between them should measure.

Tokens: the root, every joint, and every body node where ``body_nodes`` is on, in the batch's type-major
order (root, joints, bodies) of each sample. There is no absolute position index, so a body of any size
runs; the structure enters as an additive attention bias that depends only on the pair of nodes:

- ``attention_bias="hops"``: a learned scalar per head for the pair's bucket, shared by every layer (as
  T5's and Graphormer's relative biases are): the node itself, key is the query's parent (information
  flowing parent → child), key is the query's child (child → parent), or the tree distance 2, 3, ...,
  with every pair ``max_hops`` or more apart in one bucket. On a tree, distance 1 is exactly the
  parent/child pairs, so the two directions are the distance-1 bucket split in two; the table starts at
  zero, i.e. as plain attention that learns how much the structure matters.
- ``attention_bias="mix"``: the Body Transformer's BoT-Mix: layers 1, 3, ... attend only to the node
  itself and its tree neighbours (a -inf mask elsewhere), layers 2, 4, ... to all nodes, with no learned bias.

Each body's pair buckets are computed once per body (and device) and cached by :class:`TransformerNetwork`;
a forward gathers the bias of each body present from the table, ``(H, T, T)``.

Mixed bodies: two layouts compute the same function (the tests hold them equal). Per body group, attention
runs on ``(k_i, T_i, d)`` (all samples of a body have the same tokens) and the results are laid back in the
batch's node order, with nothing padded but one pass of the layers per body; or every sample is one row of a
padded ``(G, T_max, d)`` tensor whose padding is masked out of every key, one pass for all. On the five
walkers (4 to 13 tokens; CPU, one thread, on a busy machine, so only the ratios mean anything) padded took
0.3–0.4× the grouped time for a rollout step's forward (2 envs per body), 0.6–0.7× for the forward and
backward of a 64-sample minibatch, 1.2–1.3× at 320 samples and 1.5× or more at 640. So by default (``batching =
"auto"``) a batch pads when padding adds at most :data:`PAD_TOKENS_PER_GROUP` tokens per group beyond the
first, and runs per group otherwise.

Layers are pre-norm (``x + Attn(LN(x))``, ``x + FF(LN(x))``, a final LayerNorm before the output network),
which unlike post-norm needs no learning-rate warm-up (Xiong et al. 2020); attention is :func:`torch.nn.functional.scaled_dot_product_attention` with
the bias (or mask) as its float ``attn_mask``. The feed-forward network defaults to 2·d (128 for d = 64), as
AMORPHEUS's 256 for d = 128: a token carries a joint's two features, not a word, and at 2·d the network
holds 102k weights against NerveNet's default 68k (151k at 4·d), so the two are compared at a like size
(MetaMorph's 8·d is sized for 100 bodies). ReLU, as AMORPHEUS, MetaMorph and torch's encoder layer.
No dropout: PPO's ratio compares the policy of the rollout with the policy of the update, and dropout
would make them differ for the same weights.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from mtnerve.graph import GraphBatch
from mtnerve.models.config import ModelConfig
from mtnerve.models.layers import HIDDEN_GAIN, ortho_linear
from mtnerve.models.nervenet import EdgeType, NerveNet, NodeInputs
from mtnerve.morphology import Morphology

# A batch of several bodies runs as one padded tensor when padding adds at most this many tokens per group
# beyond the first, else per body group: on the CPU a pass of the layers over one group costs about what
# this many tokens cost, so small batches (a rollout step) pad and PPO minibatches of hundreds run per group.
PAD_TOKENS_PER_GROUP = 128
# Fixed rows of the bias table; the tree distances 2 .. max_hops follow (distance h at row h + 1).
SELF, KEY_IS_PARENT, KEY_IS_CHILD = 0, 1, 2


def token_nodes(m: Morphology) -> list[int]:
    """Node index (into ``m.nodes``) of each token of ``m``, in the batch's type-major order."""
    return [k for t in m.node_types for k in m.nodes_of_type(t)]


def pair_buckets(m: Morphology, max_hops: int) -> np.ndarray:
    """``(T, T)`` int64, row = query token, column = key token (:func:`token_nodes` order): ``SELF`` on the
    diagonal, ``KEY_IS_PARENT`` where the key is the query's parent, ``KEY_IS_CHILD`` where it is its
    child, else ``min(distance, max_hops) + 1`` for the pair's distance on the body tree."""
    if max_hops < 2:
        raise ValueError(f"max_hops must be at least 2 (distance 1 is the parent and child buckets), got {max_hops}")
    nodes = token_nodes(m)
    pos = {k: i for i, k in enumerate(nodes)}
    T = len(nodes)
    parent = [pos[m.nodes[k].parent] if m.nodes[k].parent >= 0 else -1 for k in nodes]
    neighbours: list[list[int]] = [[] for _ in range(T)]
    for child, p in enumerate(parent):
        if p >= 0:
            neighbours[child].append(p)
            neighbours[p].append(child)
    dist = np.full((T, T), -1, dtype=np.int64)
    for source in range(T):  # breadth first from every token: T² steps, once per body
        dist[source, source] = 0
        todo = deque([source])
        while todo:
            u = todo.popleft()
            for v in neighbours[u]:
                if dist[source, v] < 0:
                    dist[source, v] = dist[source, u] + 1
                    todo.append(v)
    if (dist < 0).any():
        raise ValueError(f"body {m.name!r}: its nodes do not form one tree")
    buckets = np.minimum(dist, max_hops) + 1
    buckets[np.arange(T), np.arange(T)] = SELF
    for child, p in enumerate(parent):
        if p >= 0:
            buckets[child, p] = KEY_IS_PARENT
            buckets[p, child] = KEY_IS_CHILD
    return buckets


@dataclass(frozen=True, eq=False)
class TokenLayout:
    """One body's tokens on one device: how many of each node type (type-major blocks), the pair buckets
    ``(T, T)`` (on the device, and on the host for the padded layout's plans) and the neighbour mask ``(T, T)``
    (0 for the node itself and its tree neighbours, -inf else)."""

    sizes: tuple[int, ...]
    buckets: Tensor
    np_buckets: np.ndarray
    neighbour_mask: Tensor


class EncoderLayer(nn.Module):
    """One pre-norm encoder layer: ``x + W_o · Attn(LN(x))``, then ``x + FF(LN(x))``.

    ``forward(x, mask) → (B, T, d)`` for ``x (B, T, d)``; ``mask``, added to the attention logits, is
    ``None`` or a float tensor broadcastable to ``(B, H, T, T)``."""

    def __init__(self, d: int, heads: int, ff: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm_attention = nn.LayerNorm(d)
        self.qkv = ortho_linear(d, 3 * d, gain=1.0)
        self.out = ortho_linear(d, d, gain=1.0)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(ortho_linear(d, ff, HIDDEN_GAIN), nn.ReLU(), ortho_linear(ff, d, gain=1.0))

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        B, T, d = x.shape
        q, k, v = self.qkv(self.norm_attention(x)).view(B, T, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if mask is not None:
            mask = mask.to(q.dtype)  # under an outer autocast q is bfloat16, and SDPA wants one dtype
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, H, T, d / H)
        x = x + self.out(a.transpose(1, 2).reshape(B, T, d))
        return x + self.ff(self.norm_ff(x))


class TransformerNetwork(NodeInputs):
    """Input models, then ``attention_layers`` encoder layers over each sample's tokens, over a :class:`GraphBatch`.

    ``forward(gb, x, roles) → {type: (N_t, d)}``: the final (normalised) states of the ``outputs`` node types,
    in the batch's node order, for ``x = {type: (N_t, F_t)}`` (what :class:`~mtnerve.models.nervenet.GraphNetwork`
    takes and gives, so NerveNet's output and value networks read it unchanged)."""

    def __init__(
        self,
        cfg: ModelConfig,
        node_types: Sequence[str],
        outputs: Sequence[str] = ("joint",),
        roles: int = 0,
        features: dict[str, int] | None = None,
    ) -> None:
        super().__init__()
        check_sizes(cfg)
        d = cfg.hidden
        self.d = d
        self.node_types = tuple(node_types)
        self.outputs = tuple(t for t in self.node_types if t in outputs)
        self.bias_kind = cfg.attention_bias
        # "mix" needs only the neighbours of each node: its buckets stop at distance 2 whatever max_hops says.
        self.max_hops = cfg.max_hops if self.bias_kind == "hops" else 2
        self._build_inputs(cfg, self.node_types, roles, features)
        self.layers = nn.ModuleList(
            [EncoderLayer(d, cfg.attention_heads, cfg.attention_ff) for _ in range(cfg.attention_layers)]
        )
        self.norm = nn.LayerNorm(d)
        if self.bias_kind == "hops":
            # Rows: SELF, KEY_IS_PARENT, KEY_IS_CHILD, distance 2, ..., distance max_hops or more.
            self.structure_bias = nn.Parameter(torch.zeros(cfg.max_hops + 2, cfg.attention_heads))
        self._layouts: dict[tuple[Morphology, torch.device], TokenLayout] = {}
        #: "auto" (see :meth:`padded`), or "grouped" / "padded" to force one layout (the tests compare them).
        self.batching = "auto"

    def layout(self, m: Morphology, device: torch.device) -> TokenLayout:
        """The tokens of body ``m`` with its pair buckets on ``device``: computed on the body's first use, then kept."""
        key = (m, device)
        lay = self._layouts.get(key)
        if lay is None:
            buckets = pair_buckets(m, self.max_hops)
            mask = np.where(buckets <= KEY_IS_CHILD, 0.0, -np.inf).astype(np.float32)
            with torch.inference_mode(False):  # plain tensors, usable under autograd whoever asks first
                lay = self._layouts[key] = TokenLayout(
                    sizes=tuple(m.num_nodes(t) for t in self.node_types),
                    buckets=torch.from_numpy(buckets).to(device),
                    np_buckets=buckets,
                    neighbour_mask=torch.from_numpy(mask).to(device),
                )
        return lay

    def masks(self, lay: TokenLayout) -> list[Tensor | None]:
        """Each layer's additive attention mask for this body: the learned bias ``(H, T, T)`` (``hops``),
        or the neighbour mask ``(T, T)`` on layers 1, 3, ... and none on 2, 4, ... (``mix``)."""
        if self.bias_kind == "hops":
            T = lay.buckets.shape[0]
            bias = self.structure_bias.index_select(0, lay.buckets.reshape(-1)).view(T, T, -1).permute(2, 0, 1)
            return [bias] * len(self.layers)
        return [lay.neighbour_mask if i % 2 == 0 else None for i in range(len(self.layers))]

    def encode(self, tokens: Tensor, masks: Sequence[Tensor | None]) -> Tensor:
        """``(B, T, d)`` tokens of ``B`` samples → their final states ``(B, T, d)``."""
        for layer, mask in zip(self.layers, masks):
            tokens = layer(tokens, mask)
        return self.norm(tokens)

    def forward(
        self,
        gb: GraphBatch,
        x: dict[str, Tensor],
        roles: Tensor | None = None,
        offsets: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """x ``{type: (N_t, F_t)}`` → final states ``{type: (N_t, d)}`` of the ``outputs`` types.
        roles: ``(N_joint,)`` each joint row's kind, for a network built with ``roles``; offsets: added
        to the initial states (a conditioned policy's code)."""
        h = self.initial_states(x, roles, offsets)
        device = h[self.node_types[0]].device
        lays = [self.layout(g.morphology, device) for g in gb.bodies]
        if self.padded(gb, lays):
            return self._forward_padded(gb, h, lays)
        return self._forward_grouped(gb, h, lays)

    def padded(self, gb: GraphBatch, lays: Sequence[TokenLayout]) -> bool:
        """Whether this batch runs as one padded tensor (see :data:`PAD_TOKENS_PER_GROUP`) rather than per group."""
        if self.batching != "auto":
            return self.batching == "padded"
        if len(gb.bodies) < 2:
            return False
        widths = [sum(lay.sizes) for lay in lays]
        waste = max(widths) * gb.num_graphs - sum(k * w for k, w in zip(gb.counts, widths))
        return waste <= PAD_TOKENS_PER_GROUP * (len(gb.bodies) - 1)

    def _forward_grouped(self, gb: GraphBatch, h: dict[str, Tensor], lays: Sequence[TokenLayout]) -> dict[str, Tensor]:
        """Attention per body group on ``(k_i, T_i, d)``, the results laid back in the batch's node order."""
        # Group i's rows of type t are contiguous (group-major, then sample, then node): k_i · n_t of them.
        rows = {t: h[t].split([k * g.num_nodes[t] for g, k in zip(gb.bodies, gb.counts)]) for t in self.node_types}
        out: dict[str, list[Tensor]] = {t: [] for t in self.outputs}
        for i, (lay, k) in enumerate(zip(lays, gb.counts)):
            tokens = torch.cat([rows[t][i].view(k, n, self.d) for t, n in zip(self.node_types, lay.sizes)], dim=1)
            y = self.encode(tokens, self.masks(lay))
            for t, part in zip(self.node_types, y.split(lay.sizes, dim=1)):
                if t in out:
                    out[t].append(part.reshape(-1, self.d))
        return {t: torch.cat(parts) for t, parts in out.items()}

    def _forward_padded(self, gb: GraphBatch, h: dict[str, Tensor], lays: Sequence[TokenLayout]) -> dict[str, Tensor]:
        """Every sample's tokens in one ``(G, T_max, d)`` tensor; the padding is masked out of every key
        (a padding query attends to itself only, so no row of the softmax is empty)."""
        plan = self._pad_plan(gb, lays)
        table = torch.cat([h[t] for t in self.node_types] + [h[self.node_types[0]].new_zeros(1, self.d)])
        tokens = table.index_select(0, plan["gather"]).view(gb.num_graphs, plan["width"], self.d)
        if self.bias_kind == "hops":
            B, T = plan["buckets"].shape[:2]
            ext = torch.cat([self.structure_bias, plan["pad_rows"]])  # + rows for a padding key, a padding self
            bias = ext.index_select(0, plan["buckets"].reshape(-1)).view(B, T, T, -1).permute(0, 3, 1, 2)
            masks = [bias.index_select(0, plan["graph_body"])] * len(self.layers)
        else:
            masks = [plan["neighbours"] if i % 2 == 0 else plan["keys"] for i in range(len(self.layers))]
        y = self.encode(tokens, masks).reshape(-1, self.d)
        return {t: y.index_select(0, plan["scatter"][t]) for t in self.outputs}

    def _pad_plan(self, gb: GraphBatch, lays: Sequence[TokenLayout]) -> dict:
        """The padded layout's index tensors for this batch structure (cached in ``gb.derived``, on ``gb.device``).

        gather: ``(G · T_max,)`` row of each token slot in ``cat(h[t] for t in types) + [a zero row]``;
        scatter[t]: ``(N_t,)`` token slot of each row of type ``t``; buckets: ``(B, T_max, T_max)`` per distinct
        body, the pair buckets padded with two extra table rows; graph_body: ``(G,)`` each graph's body;
        neighbours / keys (``mix``): ``(G, 1, T_max, T_max)`` the neighbour mask and the padding mask."""
        key = ("transformer_pad", id(self))
        plan = gb.derived.get(key)
        if plan is not None:
            return plan
        widths = [sum(lay.sizes) for lay in lays]
        width, G = max(widths), gb.num_graphs
        base, acc = {}, 0
        for t in self.node_types:
            base[t] = acc
            acc += gb.num_nodes[t]
        gather = np.full((G, width), acc, dtype=np.int64)  # acc: the zero row
        scatter: dict[str, list[np.ndarray]] = {t: [] for t in self.node_types}
        pad_key, pad_self = self.max_hops + 2, self.max_hops + 3  # the rows after the table's (max_hops + 2)
        body_ids: dict[Morphology, int] = {}
        buckets: list[np.ndarray] = []
        graph_body = np.empty(G, dtype=np.int64)
        for i, (g, k, lay, w) in enumerate(zip(gb.bodies, gb.counts, lays, widths)):
            g0 = gb.graph_offsets[i]
            col = 0
            for t, n in zip(self.node_types, lay.sizes):
                local = np.arange(k, dtype=np.int64)[:, None] * n + np.arange(n, dtype=np.int64)[None]
                gather[g0 : g0 + k, col : col + n] = base[t] + gb.node_offsets[t][i] + local
                slots = (g0 + np.arange(k, dtype=np.int64))[:, None] * width + col + np.arange(n, dtype=np.int64)
                scatter[t].append(slots.reshape(-1))
                col += n
            b = body_ids.get(g.morphology)
            if b is None:
                b = body_ids[g.morphology] = len(buckets)
                padded = np.full((width, width), pad_key, dtype=np.int64)
                padded[:w, :w] = lay.np_buckets
                padded[np.arange(w, width), np.arange(w, width)] = pad_self
                buckets.append(padded)
            graph_body[g0 : g0 + k] = b
        stacked = np.stack(buckets)
        plan = {
            "width": width,
            "gather": gb.tensor(gather.reshape(-1)),
            "scatter": {t: gb.tensor(np.concatenate(v)) for t, v in scatter.items()},
            "buckets": gb.tensor(stacked),
            "graph_body": gb.tensor(graph_body),
        }
        if self.bias_kind == "hops":
            heads = self.structure_bias.shape[1]
            plan["pad_rows"] = gb.tensor(np.array([[-np.inf] * heads, [0.0] * heads], dtype=np.float32))
        else:
            per_graph = stacked[graph_body][:, None]  # (G, 1, T_max, T_max)
            near = (per_graph <= KEY_IS_CHILD) | (per_graph == pad_self)
            plan["neighbours"] = gb.tensor(np.where(near, 0.0, -np.inf).astype(np.float32))
            plan["keys"] = gb.tensor(np.where(per_graph != pad_key, 0.0, -np.inf).astype(np.float32))
        gb.derived[key] = plan
        return plan


def check_sizes(cfg: ModelConfig) -> None:
    """Refuse transformer sizes that cannot build, naming the option."""
    for name in ("attention_layers", "attention_heads", "attention_ff"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(cfg, name)}")
    if cfg.hidden % cfg.attention_heads:
        raise ValueError(
            f"ModelConfig.hidden ({cfg.hidden}) must be a multiple of attention_heads ({cfg.attention_heads})"
        )
    if cfg.attention_bias == "hops" and cfg.max_hops < 2:
        raise ValueError(f"ModelConfig.max_hops must be at least 2, got {cfg.max_hops}")


class NodeTransformer(NerveNet):
    """The transformer policy (and value) over any bodies: NerveNet with its propagation replaced by
    :class:`TransformerNetwork`. See the module docstring."""

    def _network(
        self,
        cfg: ModelConfig,
        node_types: Sequence[str],
        edge_types: Sequence[EdgeType],
        steps: int,
        outputs: Sequence[str],
        roles: int,
        features: dict[str, int],
    ) -> nn.Module:
        return TransformerNetwork(cfg, node_types, outputs, roles, features)

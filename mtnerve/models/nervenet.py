"""NerveNet (Wang et al., ICLR 2018): one graph network that drives any body, and TreeNet.

Each node type has an input model (features → state ``h⁰`` of size ``d``; with ``role_embedding`` a joint's
``h⁰`` is its input model's output, ``d - d/2`` wide, beside a learned row of its stem); T propagation steps each
send a message per edge type from every source node, aggregate the messages arriving at each node
and update the node's state (a GRU cell per node type by default); one output network maps each
joint's final state to that joint's action mean. Propagation and output weights are shared by every
body, so the policy has no body-specific parameter except an optional per-task value MLP.

Aggregation: messages of one edge type are reduced per destination node by ``mean`` / ``sum`` /
``max`` (0 for a node with no incoming edge of that type); the results of the edge types that end
at a node type are then **summed** (as PyG's ``HeteroConv(aggr="sum")``), so a joint gets "its
parent's message + the mean of its children's messages" under mean aggregation.

The whole mixed-body batch is one :class:`~mtnerve.graph.GraphBatch`; the index plans of every step
(which message rows each node sums, the inverse in-degrees for ``mean``) are built once per batch
structure, since the graphs are fixed (and on the structure's device, the policy's: a policy on a GPU
reads cached index tensors of its own device). Each step's reference is :meth:`GraphNetwork._step` (messages,
``index_select`` + ``index_add_`` over one message table per source type, update); the default network
(one-Linear messages, mean/sum aggregation, GRU) runs on the fast backend's fused C++ step instead where
:func:`mtnerve.fast.propagation.supports` says it computes it.

TreeNet (the paper's baseline) is the same network on a star graph (root ↔ every joint) with one
propagation step.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from mtnerve import fast
from mtnerve.graph import GraphBatch, GraphBatchCache, star_edge_types
from mtnerve.models.base import Body, Policy, PolicyOutput
from mtnerve.models.config import MODEL_CHOICES, ModelConfig
from mtnerve.models.layers import POLICY_GAIN, VALUE_GAIN, mlp, ortho_linear
from mtnerve.morphology import NODE_FEATURES, Morphology
from mtnerve.precision import propagation_autocast

EdgeType = tuple[str, str, str]


def _key(et: EdgeType) -> str:
    return "__".join(et)


def _check(name: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ValueError(f"ModelConfig.{name} must be one of {tuple(allowed)}, got {value!r}")


class EdgeAttention(nn.Module):
    """Single-head graph attention for one edge type (GAT-style, written here to stay inside the
    fused batch layout): ``z_u = W h_u``, ``e_uv = LeakyReLU(a·z_u + b·h_v)``,
    ``out_v = tanh(Σ_u softmax_v(e)_uv z_u)`` over the incoming edges of ``v`` (0 if none)."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.lin = ortho_linear(d, d)
        self.att_src = nn.Parameter(torch.zeros(d))
        self.att_dst = nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.att_src, std=d**-0.5)
        nn.init.normal_(self.att_dst, std=d**-0.5)

    def forward(self, h_src: Tensor, h_dst: Tensor, src: Tensor, dst: Tensor) -> Tensor:
        """h_src ``(N_s, d)``, h_dst ``(N_d, d)``, src/dst ``(E,)`` → ``(N_d, d)``."""
        z = self.lin(h_src)
        score = nn.functional.leaky_relu((z @ self.att_src)[src] + (h_dst @ self.att_dst)[dst], 0.2)
        n_dst = h_dst.shape[0]
        peak = torch.full((n_dst,), -torch.inf, dtype=score.dtype, device=score.device)
        peak = peak.scatter_reduce(0, dst, score, "amax")
        w = torch.exp(score - peak[dst])
        denom = torch.zeros(n_dst, dtype=w.dtype, device=w.device).index_add_(0, dst, w)
        alpha = w / denom[dst]
        out = torch.zeros_like(h_dst).index_add_(0, dst, z[src] * alpha[:, None])
        return torch.tanh(out)


class NodeInputs(nn.Module):
    """The per-node-type input models (features → initial state of size ``d``) and the joints' optional
    role embedding: the part of a graph policy's network that turns node features into node states,
    shared by :class:`GraphNetwork` and the transformer's network (``mtnerve/models/transformer.py``).

    A subclass calls :meth:`_build_inputs` from its ``__init__`` (the modules become its own
    attributes, ``input`` and ``role``, so parameter names do not depend on who built them)."""

    def _build_inputs(
        self, cfg: ModelConfig, node_types: Sequence[str], roles: int, features: dict[str, int] | None
    ) -> None:
        d = cfg.hidden
        # With ``roles`` (the number of joint kinds), a joint's initial state is its input model's output
        # (d - d/2 wide) beside a learned embedding of its kind (d/2): the original NerveNet's node embedding.
        self.role_width = d // 2 if roles and "joint" in node_types else 0
        widths = {t: d - (self.role_width if t == "joint" else 0) for t in node_types}
        # Input widths: each node type's feature count (NODE_FEATURES, or the bodies' vocabulary given).
        fin = {t: len(names) for t, names in NODE_FEATURES.items()} | (features or {})
        self.input = nn.ModuleDict(
            {t: mlp(fin[t], cfg.input_layers, widths[t], out_activation=True) for t in node_types}
        )
        if self.role_width:
            # Each column scaled to unit norm over the kinds, as the original initialises its embedding table.
            table = torch.randn(roles, self.role_width)
            self.role = nn.Parameter(table / table.norm(dim=0, keepdim=True))

    def initial_states(
        self, x: dict[str, Tensor], roles: Tensor | None = None, offsets: dict[str, Tensor] | None = None
    ) -> dict[str, Tensor]:
        """x ``{type: (N_t, F_t)}`` → initial states ``{type: (N_t, d)}`` of the types with an input model
        (float32 even under an outer autocast). roles: ``(N_joint,)`` each joint row's kind, when built with roles.
        offsets: ``{type: (N_t, d)}`` added to the states (a conditioned policy's code of each node's sample)."""
        h = {t: self.input[t](x[t]).float() for t in self.input}
        if self.role_width:
            if roles is None:
                raise ValueError(f"this {type(self).__name__} embeds joint kinds: give each joint row's kind (roles)")
            h["joint"] = torch.cat([h["joint"], self.role.index_select(0, roles)], dim=-1)
        for t, offset in (offsets or {}).items():
            h[t] = h[t] + offset
        return h


class GraphNetwork(NodeInputs):
    """Input models, T propagation steps and per-node-type updates over a :class:`GraphBatch`.

    ``forward(gb, x) → {type: (N_t, d)}`` final states of the node types in ``outputs``, for
    ``x = {type: (N_t, F_t)}``. Weights are shared across the T steps (as in NerveNet and GGNN).

    Only what can reach an output is built and run: working back from ``outputs``, step ``s`` updates
    the node types whose states step ``s + 1`` reads (TreeNet's single step, for instance, never
    updates the root unless a value readout reads it). So every parameter gets a gradient, and the
    last step skips updates nobody reads.
    """

    def __init__(
        self,
        cfg: ModelConfig,
        node_types: Sequence[str],
        edge_types: Sequence[EdgeType],
        steps: int,
        outputs: Sequence[str] = ("joint",),
        roles: int = 0,
        features: dict[str, int] | None = None,
    ) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError(f"propagation_steps must be at least 1, got {steps}")
        d = cfg.hidden
        self.d = d
        self.steps = steps
        self.message_kind = cfg.message
        self.aggregation = cfg.aggregation
        self.update_kind = cfg.update
        self.outputs = tuple(t for t in node_types if t in outputs)

        # Work back from the outputs: which types each step updates, which edges it uses.
        updated: list[tuple[str, ...]] = [()] * steps
        live = set(self.outputs)
        used_edges: set[EdgeType] = set()
        for step in reversed(range(steps)):
            updated[step] = tuple(t for t in node_types if t in live)
            into = [et for et in edge_types if et[2] in live]
            used_edges |= set(into)
            live |= {et[0] for et in into}
        self.updated = updated
        self.node_types = tuple(t for t in node_types if t in live)  # states entering step 0
        self.edge_types = tuple(et for et in edge_types if et in used_edges)
        update_types = sorted({t for u in updated for t in u}, key=list(node_types).index)
        # Outgoing edge types of each source type, in a fixed order: row j of a source's message block.
        self.out_edges = {t: [et for et in self.edge_types if et[0] == t] for t in self.node_types}
        # One Linear per source type computes the messages of all its edge types (a column block each).
        self.linear_messages = cfg.message == "mlp" and not cfg.message_layers
        self.variant = fast.propagation.Variant(cfg.message, tuple(cfg.message_layers), cfg.aggregation, cfg.update)
        # Under train.precision=bfloat16 the variants the fused step computes run their propagation in bf16
        # (its tables; here autocast), so that both paths of a variant compute the same function; others stay float32.
        self.bf16_step = self.variant in fast.propagation.SUPPORTED

        self._build_inputs(cfg, self.node_types, roles, features)
        if cfg.message == "attention":
            self.message = nn.ModuleDict({_key(et): EdgeAttention(d) for et in self.edge_types})
        elif self.linear_messages:
            self.message = nn.ModuleDict(
                {t: nn.Sequential(ortho_linear(d, d * len(es)), nn.Tanh()) for t, es in self.out_edges.items() if es}
            )
        else:
            self.message = nn.ModuleDict(
                {_key(et): mlp(d, cfg.message_layers, d, out_activation=True) for et in self.edge_types}
            )
        if cfg.update == "gru":
            self.update = nn.ModuleDict({t: nn.GRUCell(d, d) for t in update_types})
        else:
            self.update = nn.ModuleDict({t: nn.Sequential(ortho_linear(2 * d, d), nn.Tanh()) for t in update_types})

    # ------------------------------------------------------------------ fixed index plans
    def _plan(self, gb: GraphBatch, dst_types: tuple[str, ...]) -> dict:
        """Index tensors for one step that updates ``dst_types`` (cached in ``gb.derived``, on ``gb.device``).

        Each source type's message block has one row per (source node, outgoing edge type); the
        step's output stacks the ``dst_types`` rows. Per source type: the block rows each edge reads,
        the output row it adds to and its weight (1 / in-degree for mean, 1 for sum); ``np_by_source``
        holds the same as host arrays, for the fused CPU step's plan."""
        key = ("mp", id(self), dst_types)
        plan = gb.derived.get(key)
        if plan is not None:
            return plan
        n = gb.num_nodes
        edges = [et for et in self.edge_types if et[2] in dst_types]
        dst_base, acc = {}, 0
        for t in dst_types:
            dst_base[t] = acc
            acc += n[t]
        by_source, np_by_source, per_type = {}, {}, {}
        for t in self.node_types:
            mine = [et for et in edges if et[0] == t]
            if not mine:
                continue
            sizes = [gb.np_edge_index[et].shape[1] for et in mine]
            offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64).tolist()
            src = np.empty(offs[-1], dtype=np.int64)
            dst = np.empty(offs[-1], dtype=np.int64)
            w = np.ones(offs[-1], dtype=np.float32)
            n_out = len(self.out_edges[t])
            for i, et in enumerate(mine):
                a, b = offs[i], offs[i + 1]
                ei = gb.np_edge_index[et]
                np.multiply(ei[0], n_out, out=src[a:b])
                src[a:b] += self.out_edges[t].index(et)
                np.add(ei[1], dst_base[et[2]], out=dst[a:b])
                if self.aggregation == "mean":
                    w[a:b] = gb.inv_deg[et]
                if self.aggregation == "max" or self.message_kind == "attention":
                    # (rows of the source's message block, type-local targets, type-local sources)
                    per_type[et] = (gb.tensor(src[a:b]), gb.tensor(ei[1]), gb.tensor(ei[0]))
            np_by_source[t] = (src, dst, w[:, None])
            by_source[t] = tuple(gb.tensor(x) for x in np_by_source[t])
        plan = {
            "edges": edges,
            "by_source": by_source,
            "np_by_source": np_by_source,
            "sizes": [n[t] for t in dst_types],
            "n_all": acc,
            "per_type": per_type,
        }
        gb.derived[key] = plan
        return plan

    def _fast_spec(self, gb: GraphBatch, dst_types: tuple[str, ...], plan: dict) -> fast.propagation.StepSpec:
        """The fused step's :class:`~mtnerve.fast.propagation.StepSpec` of a step that updates ``dst_types``
        (built on first use, kept in the step's plan)."""
        spec = plan.get("fast_spec")
        if spec is not None:
            return spec
        n, by_source = gb.num_nodes, plan["np_by_source"]
        sources = tuple(by_source)
        slots = {t: len(self.out_edges[t]) if t in self.message else 0 for t in self.node_types}
        aggregation = fast.propagation.AggregationPlan(
            [n[t] * slots[t] for t in sources],
            [by_source[t][0] for t in sources],
            [by_source[t][1] for t in sources],
            [by_source[t][2] for t in sources],
            plan["n_all"],
        )
        spec = plan["fast_spec"] = fast.propagation.StepSpec(
            in_types=tuple(t for t in self.node_types if t in sources or t in dst_types),
            sources=sources,
            dst_types=dst_types,
            sizes=tuple(n[t] for t in dst_types),
            slots=slots,
            has_update={t: t in self.update for t in self.node_types},
            aggregation=aggregation,
        )
        return spec

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        gb: GraphBatch,
        x: dict[str, Tensor],
        roles: Tensor | None = None,
        offsets: dict[str, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """x ``{type: (N_t, F_t)}`` → final states ``{type: (N_t, d)}`` of the ``outputs`` types.
        roles: ``(N_joint,)`` each joint row's kind, for a network built with ``roles``; offsets: added
        to the initial states (:meth:`NodeInputs.initial_states`)."""
        h = self.initial_states(x, roles, offsets)
        step_params = [*self.message.parameters(), *self.update.parameters()]
        weights = self._fast_weights() if fast.propagation.supports(self.variant, [*h.values(), *step_params]) else None
        for step in range(self.steps):
            dst_types = self.updated[step]
            plan = self._plan(gb, dst_types)
            if weights is not None and plan["by_source"]:
                h = fast.propagation.step(self._fast_spec(gb, dst_types, plan), h, weights, self.d)
            else:
                h = self._step(h, dst_types, plan)  # types not updated at this step are never read again
        return h

    def _step(self, h: dict[str, Tensor], dst_types: tuple[str, ...], plan: dict) -> dict[str, Tensor]:
        """One propagation step, the reference: every edge's message, aggregated per destination node
        and edge type (summed over edge types), then each updated type's update. ``h`` ``{type: (N_t, d)}``
        → ``{type: (N_t, d)}`` for ``dst_types``."""
        with propagation_autocast() if self.bf16_step else nullcontext():
            m = self._aggregate(h, dst_types, plan)
            if self.update_kind == "gru":
                return {t: self.update[t](m[t], h[t]) for t in dst_types}
            return {t: self.update[t](torch.cat([m[t], h[t]], dim=-1)) for t in dst_types}

    def _fast_weights(self) -> fast.propagation.Weights:
        """The fused step's view of the message and GRU parameters (with the stacked projections)."""
        weights: fast.propagation.Weights = {t: {} for t in self.node_types}
        for t, lin in self.message.items():
            weights[t].update(w_msg=lin[0].weight, b_msg=lin[0].bias)
        for t, c in self.update.items():
            weights[t].update(w_ih=c.weight_ih, b_ih=c.bias_ih, w_hh=c.weight_hh, b_hh=c.bias_hh)
        return fast.propagation.add_projections(weights)

    def _message_block(self, h: dict[str, Tensor], t: str) -> Tensor:
        """Messages of every outgoing edge type of source type ``t``, one row per (node, edge type):
        ``(N_t · |out_edges(t)|, d)``."""
        if self.linear_messages:
            return self.message[t](h[t]).reshape(-1, self.d)
        msgs = [self.message[_key(et)](h[t]) for et in self.out_edges[t]]
        return torch.stack(msgs, dim=1).reshape(-1, self.d)

    def _aggregate(self, h: dict[str, Tensor], dst_types: tuple[str, ...], plan: dict) -> dict[str, Tensor]:
        """Incoming messages per node of ``dst_types``, summed over edge types: ``{type: (N_t, d)}``."""
        if not plan["edges"]:
            return {t: torch.zeros_like(h[t]) for t in dst_types}
        if self.message_kind == "attention":
            out = {t: torch.zeros_like(h[t]) for t in dst_types}
            for et in plan["edges"]:
                s, _, d = et
                _, dst, src = plan["per_type"][et]
                out[d] = out[d] + self.message[_key(et)](h[s], h[d], src, dst)
            return out
        blocks = {t: self._message_block(h, t) for t in plan["by_source"]}
        if self.aggregation == "max":
            out = {t: torch.zeros_like(h[t]) for t in dst_types}
            for et in plan["edges"]:
                d = et[2]
                rows, dst, _ = plan["per_type"][et]
                if dst.numel() == 0:
                    continue
                red = torch.zeros_like(h[d]).scatter_reduce(
                    0, dst[:, None].expand(-1, self.d), blocks[et[0]][rows], "amax", include_self=False
                )
                out[d] = out[d] + red
            return out
        if self.aggregation in ("mean", "sum"):  # the plan's edge weights are 1 / in-degree or 1
            return self._sum_messages(blocks, dst_types, plan, h)
        raise ValueError(f"GraphNetwork: no aggregation {self.aggregation!r}")

    def _sum_messages(
        self, blocks: dict[str, Tensor], dst_types: tuple[str, ...], plan: dict, h: dict[str, Tensor]
    ) -> dict[str, Tensor]:
        """Mean/sum aggregation of the message blocks into ``{type: (N_t, d)}`` for ``dst_types``."""
        if not plan["edges"]:
            return {t: torch.zeros_like(h[t]) for t in dst_types}
        # One dtype for the table (under an outer autocast the blocks may be bfloat16, the weights are float32).
        dtype = torch.promote_types(next(iter(blocks.values())).dtype, torch.float32)
        total = torch.zeros(plan["n_all"], self.d, dtype=dtype, device=h[dst_types[0]].device)
        for t, (src, dst, w) in plan["by_source"].items():
            total.index_add_(0, dst, blocks[t].index_select(0, src).to(dtype) * w)
        return dict(zip(dst_types, total.split(plan["sizes"])))


class ValueReadout(nn.Module):
    """State value from final node states: the root's state, or the per-graph mean of each node
    type's states concatenated. ``forward(gb, h) → (G,)``."""

    def __init__(self, cfg: ModelConfig, node_types: Sequence[str]) -> None:
        super().__init__()
        self.readout = cfg.value_readout
        self.node_types = tuple(node_types)
        width = cfg.hidden * (len(self.node_types) if self.readout == "pool" else 1)
        self.head = mlp(width, cfg.value_layers, 1, out_gain=VALUE_GAIN)

    def forward(self, gb: GraphBatch, h: dict[str, Tensor]) -> Tensor:
        if self.readout == "root":
            return self.head(h["root"]).squeeze(-1)  # one root per graph, in graph order
        pooled = []
        for t in self.node_types:
            key = ("pool_inv", t)
            inv = gb.derived.get(key)
            if inv is None:
                counts = (gb.ptr[t][1:] - gb.ptr[t][:-1]).to(torch.float32)
                inv = gb.derived[key] = (1.0 / counts.clamp(min=1.0))[:, None]
            s = torch.zeros(gb.num_graphs, h[t].shape[1], dtype=h[t].dtype, device=h[t].device)
            s = s.index_add_(0, gb.batch[t], h[t])
            pooled.append(s * inv)
        return self.head(torch.cat(pooled, dim=-1)).squeeze(-1)


class NerveNet(Policy):
    """NerveNet policy (and value) over any bodies of the same node-type kind. See the module docstring."""

    supports_unseen_bodies = True
    per_task = ("value_mlps",)
    value_modules = ("value_mlps", "value_net", "value_readout")
    graph = "tree"

    def __init__(self, cfg: ModelConfig, morphologies: Sequence[Morphology], conditions: int = 0) -> None:
        """``conditions``: the width of a code given with every sample (DIAYN's skill one-hot): a learned
        linear map of it is added to the initial state of every node of that sample's graph, so every
        joint sees it from the first step, however far from the root, and any body takes the same code."""
        super().__init__(morphologies)
        for name, allowed in MODEL_CHOICES.items():
            _check(name, getattr(cfg, name), allowed)
        if not self.morphologies:
            raise ValueError("NerveNet needs at least one training body")
        self.cfg = cfg
        self._graph_morphs: dict[Morphology, Morphology] = {}
        observed = {m.contact_obs for m in self.morphologies}
        if len(observed) > 1:
            raise ValueError(
                "NerveNet's training bodies must all be observed with contacts (contact_obs) or all without"
            )
        self.contact_obs = observed.pop()
        features = {t: len(names) for t, names in self.morphologies[0].vocabulary.items()}
        node_types = self._graph_morphology(self.morphologies[0]).node_types
        edge_types = self._edge_types(node_types)
        steps = 1 if self.graph == "star" else cfg.propagation_steps
        self.cache = GraphBatchCache(self.graph)

        # Joint stems seen in training, in a fixed order: the per-stem output heads, log stds and role embeddings.
        self.stems: tuple[str, ...] = tuple(sorted({s for m in self.morphologies for s in m.joint_stems}))
        self._stem_id = {s: i for i, s in enumerate(self.stems)}
        roles = len(self.stems) if cfg.role_embedding else 0

        readout_types = tuple(node_types) if cfg.value_readout == "pool" else ("root",)
        policy_outputs = ("joint",) + (readout_types if cfg.value == "shared" else ())
        self.policy_net = self._network(cfg, node_types, edge_types, steps, policy_outputs, roles, features)
        # Per joint: its action mean, and under log_std="state" its log std as a second output.
        outs = 2 if cfg.log_std == "state" else 1
        if cfg.output == "shared":
            self.action_head = mlp(cfg.hidden, cfg.output_layers, outs, out_gain=POLICY_GAIN)
        else:
            self.action_head = nn.ModuleDict(
                {s: mlp(cfg.hidden, cfg.output_layers, outs, out_gain=POLICY_GAIN) for s in self.stems}
            )
        if cfg.log_std != "state":
            n_log_std = 1 if cfg.log_std == "shared" else len(self.stems)
            self.log_std = nn.Parameter(torch.full((n_log_std,), float(cfg.init_log_std)))

        if cfg.value == "mlp":
            self.value_mlps = nn.ModuleList(
                [mlp(m.obs_dim, cfg.value_layers, 1, out_gain=VALUE_GAIN) for m in self.morphologies]
            )
        else:
            self.value_net = (
                self._network(cfg, node_types, edge_types, steps, readout_types, roles, features)
                if cfg.value == "gnn"
                else None
            )
            self.value_readout = ValueReadout(cfg, node_types)
        self.condition = nn.Linear(conditions, cfg.hidden, bias=False) if conditions else None

    def _edge_types(self, node_types: Sequence[str]) -> tuple[EdgeType, ...]:
        return self._graph_morphology(self.morphologies[0]).edge_types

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
        """The network from node features to final node states, ``forward(gb, x, roles) → {type: (N_t, d)}``
        for the ``outputs`` types: the policy's and (value='gnn') the value's. A subclass replaces it to
        change only how node states are computed (the transformer), keeping everything around it."""
        return GraphNetwork(cfg, node_types, edge_types, steps, outputs, roles, features)

    # ------------------------------------------------------------------ bodies
    def _graph_morphology(self, m: Morphology) -> Morphology:
        """``m`` itself, or the same body re-read with the configured ``body_nodes`` (same obs layout)."""
        if m.contact_obs != self.contact_obs:
            raise ValueError(
                f"body {m.name!r} is observed {'with' if m.contact_obs else 'without'} its contacts, and this model "
                f"was trained {'with' if self.contact_obs else 'without'} (contact_obs): its node features differ"
            )
        if m.body_nodes == self.cfg.body_nodes:
            return m
        g = self._graph_morphs.get(m)
        if g is None:
            if not Path(m.source).is_file():
                raise ValueError(
                    f"body {m.name!r} was built with body_nodes={m.body_nodes} but the model wants "
                    f"body_nodes={self.cfg.body_nodes}, and its source {m.source!r} is not a file to re-read"
                )
            g = Morphology.from_xml(m.source, body_nodes=self.cfg.body_nodes, name=m.name, contact_obs=m.contact_obs)
            self._graph_morphs[m] = g
        return g

    def _stem_ids(self, m: Morphology) -> np.ndarray:
        """Per-stem head/log-std index of each joint row of ``m``; a clear error for an unseen stem."""
        missing = sorted(set(m.joint_stems) - set(self._stem_id))
        if missing:
            raise ValueError(
                f"body {m.name!r} has joint stems {missing} that this model's per-stem output, log std or role "
                f"embedding was not built for (known stems: {list(self.stems)}); only a model with output='shared', "
                "log_std='shared' and role_embedding=false drives it"
            )
        return np.asarray([self._stem_id[s] for s in m.joint_stems], dtype=np.int64)

    def _joint_roles(self, gb: GraphBatch) -> Tensor | None:
        """``(N_joint,)`` the kind (stem index) of every joint row of the batch, for the role embedding;
        None without one. Cached in ``gb.derived``."""
        if not self.cfg.role_embedding:
            return None
        roles = gb.derived.get("joint_roles")
        if roles is None:
            ids = [np.tile(self._stem_ids(g.morphology), k) for g, k in zip(gb.bodies, gb.counts)]
            roles = gb.derived["joint_roles"] = gb.tensor(np.concatenate(ids))
        return roles

    def _body_log_stds(self, gb: GraphBatch) -> list[Tensor]:
        """``(A_i,)`` log std of each actuator of each group's body (the per-stem rows cached in ``gb.derived``)."""
        if self.cfg.log_std == "shared":
            return [self.log_std.expand(g.morphology.act_dim) for g in gb.bodies]
        rows = gb.derived.get("log_std_rows")
        if rows is None:
            rows = [gb.tensor(self._stem_ids(g.morphology)[g.morphology.action_to_joint]) for g in gb.bodies]
            gb.derived["log_std_rows"] = rows
        return [self.log_std[r] for r in rows]

    def _actions(self, gb: GraphBatch, h_joint: Tensor) -> Tensor:
        """Joint states ``(N_joint, d)`` → action means ``(N_joint,)`` (``(N_joint, 2)``: means and log stds,
        under log_std="state")."""
        squeeze = self.cfg.log_std != "state"
        if self.cfg.output == "shared":
            out = self.action_head(h_joint)
            return out.squeeze(-1) if squeeze else out
        plan = gb.derived.get("stem_rows")
        if plan is None:
            ids = np.concatenate([np.tile(self._stem_ids(g.morphology), k) for g, k in zip(gb.bodies, gb.counts)])
            order = np.argsort(ids, kind="stable")
            present = np.unique(ids)
            rows = {int(s): gb.tensor(np.flatnonzero(ids == s)) for s in present}
            plan = gb.derived["stem_rows"] = (rows, gb.tensor(np.argsort(order)))
        rows, inverse = plan
        parts = [self.action_head[self.stems[s]](h_joint.index_select(0, r)) for s, r in rows.items()]
        out = torch.cat(parts)[inverse]
        return out.squeeze(-1) if squeeze else out

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        obs: Sequence[Tensor],
        bodies: Sequence[Body],
        with_value: bool = True,
        condition: Sequence[Tensor] | None = None,
    ) -> PolicyOutput:
        """obs[i] ``(k_i, obs_dim_i)`` of body ``bodies[i]`` → per group mean ``(k_i, A_i)``,
        log std ``(A_i,)``, value ``(k_i,)`` (``None`` entries for unseen bodies under value='mlp').
        condition[i]: ``(k_i, conditions)``, each sample's code, for a model built with ``conditions``."""
        resolved = [self.resolve(b) for b in bodies]
        gmorphs = [self._graph_morphology(m) for _, m in resolved]
        device = obs[0].device if len(obs) else None  # the structure's tensors follow the observations'
        gb = self.cache.get([(g, o.shape[0]) for g, o in zip(gmorphs, obs)], device)
        return self._forward_graph(gb, gb.node_features(obs), obs, resolved, with_value, self._offsets(gb, condition))

    def _offsets(self, gb: GraphBatch, condition: Sequence[Tensor] | None) -> dict[str, Tensor] | None:
        """Each node's share of its sample's code: ``{type: (N_t, d)}``, the code's map gathered by graph."""
        if (condition is None) != (self.condition is None):
            raise ValueError("this model takes a condition with every sample" if self.condition is not None
                             else "this model was built without conditions: it takes none")  # fmt: skip
        if condition is None:
            return None
        code = self.condition(torch.cat(list(condition)).float())  # (G, d), graphs in group order
        return {t: code.index_select(0, gb.batch[t]) for t in self.policy_net.input}

    def joint_states(self, obs: Sequence[Tensor], bodies: Sequence[Body]) -> list[Tensor]:
        """obs[i] ``(k_i, obs_dim_i)`` (normalised) → the joints' final propagation states per group,
        ``(k_i, J_i, d)`` in the body's joint order: what the shared output network reads (the paper's
        PCA of joint states)."""
        resolved = [self.resolve(b) for b in bodies]
        gmorphs = [self._graph_morphology(m) for _, m in resolved]
        gb = self.cache.get([(g, o.shape[0]) for g, o in zip(gmorphs, obs)], obs[0].device if len(obs) else None)
        h = self.policy_net(gb, gb.node_features(obs), self._joint_roles(gb))["joint"]
        sizes = [g.num_nodes("joint") for g in gmorphs]
        parts = h.split([k * n for (_, k), n in zip([(g, o.shape[0]) for g, o in zip(gmorphs, obs)], sizes)])
        return [part.reshape(o.shape[0], n, -1) for part, o, n in zip(parts, obs, sizes)]

    def forward_heterodata(
        self, data, obs: Sequence[Tensor], bodies: Sequence[Body], with_value: bool = True
    ) -> PolicyOutput:
        """The same forward from a PyG ``Batch.from_data_list`` of the groups' per-sample graphs (group-major
        order, node features already in ``data``); ``obs`` is still needed by value='mlp'. Uncached: it
        rebuilds the index plans every call, which is what :meth:`forward` avoids."""
        from mtnerve.graph import GraphBatch

        resolved = [self.resolve(b) for b in bodies]
        gmorphs = [self._graph_morphology(m) for _, m in resolved]
        gb = GraphBatch.from_heterodata(data, [(self.cache.body(g), o.shape[0]) for g, o in zip(gmorphs, obs)])
        x = {t: data[t].x for t in gb.node_types}
        return self._forward_graph(gb, x, obs, resolved, with_value)

    def _forward_graph(self, gb, x, obs, resolved, with_value: bool, offsets=None) -> PolicyOutput:
        h = self.policy_net(gb, x, self._joint_roles(gb), offsets)
        actions = self._actions(gb, h["joint"]).float()
        if self.cfg.log_std == "state":  # per sample: (k_i, A_i) log stds beside the means
            mean, log_std = gb.split_actions(actions[:, 0]), gb.split_actions(actions[:, 1])
        else:
            mean, log_std = gb.split_actions(actions), self._body_log_stds(gb)
        value = self._values(gb, x, h, obs, resolved) if with_value else None
        return PolicyOutput(mean=mean, log_std=log_std, value=value)

    def _values(self, gb, x, h, obs, resolved) -> list[Tensor | None]:
        if self.cfg.value == "mlp":
            return [
                None if task is None else self.value_mlps[task](o).squeeze(-1).float()
                for o, (task, _) in zip(obs, resolved)
            ]
        hv = h if self.value_net is None else self.value_net(gb, x, self._joint_roles(gb))
        return gb.split_graphs(self.value_readout(gb, hv).float())


class TreeNet(NerveNet):
    """The paper's TreeNet: the NerveNet network on a star graph (root ↔ every joint), one step."""

    graph = "star"

    def _edge_types(self, node_types: Sequence[str]) -> tuple[EdgeType, ...]:
        return star_edge_types(node_types)

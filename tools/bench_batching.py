"""Benchmark: what the cached GraphBatch saves over PyG collation, per rollout step and per minibatch.

Five walkers x 16 envs (gymnasium's MJCF files if morphologies/ is absent). One intra-op thread.
(a) per step: per-env ``Morphology.to_heterodata(obs)`` + ``Batch.from_data_list`` + the NerveNet forward;
(b) per step: fill the cached GraphBatch by index gathers + the same forward. Both without grad,
timed alternately. (a') is (a) with the per-env graphs prebuilt (only collation per step).
The last line is ``speedup_vs_from_data_list=<(a)/(b)>`` (construction plus forward).

Usage: python tools/bench_batching.py [--reps N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from torch_geometric.data import Batch

from mtnerve.graph import GraphBatch, GraphBatchCache
from mtnerve.models import ModelConfig, build_model, gaussian_entropy, gaussian_log_prob
from mtnerve.morphology import Morphology


def load_bodies() -> tuple[list[Morphology], str]:
    from mtnerve.walkers import WALKER_SPECS

    paths = [spec.xml_path for spec in WALKER_SPECS.values()]
    if all(Path(p).is_file() for p in paths):
        return [Morphology.from_xml(p) for p in paths], "morphologies/Walker-*.xml"
    import gymnasium

    assets = Path(gymnasium.__file__).parent / "envs/mujoco/assets"
    names = ["hopper", "walker2d_v5", "half_cheetah", "swimmer", "ant"]
    return [Morphology.from_xml(assets / f"{n}.xml") for n in names], "gymnasium assets (morphologies/ missing)"


def median_ms(fn, reps: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def interleaved_ms(fa, fb, reps: int, warmup: int = 5) -> tuple[float, float]:
    """Medians of ``fa`` and ``fb`` timed alternately, so that load from other processes on a shared
    machine hits both alike."""
    for _ in range(warmup):
        fa(), fb()
    ta, tb = [], []
    for _ in range(reps):
        t = time.perf_counter()
        fa()
        ta.append(time.perf_counter() - t)
        t = time.perf_counter()
        fb()
        tb.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ta), 1e3 * statistics.median(tb)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--envs", type=int, default=16)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    bodies, source = load_bodies()
    tasks = list(range(len(bodies)))
    model = build_model(ModelConfig(), bodies)  # NerveNet defaults: d 64, T 4, GRU, mean, value MLP
    k = args.envs
    obs = [torch.randn(k, m.obs_dim) for m in bodies]
    n_nodes = sum(k * len(m.nodes) for m in bodies)
    print(f"bodies: {source}: " + ", ".join(f"{m.name}({len(m.nodes)} nodes)" for m in bodies))
    print(f"torch {torch.__version__}, torch.set_num_threads(1); medians of {args.reps} reps after warm-up")
    print(f"rollout step: {len(bodies)} bodies x {k} envs = {len(bodies) * k} graphs, {n_nodes} nodes\n")

    def build_pyg():
        return Batch.from_data_list([m.to_heterodata(o[j]) for m, o in zip(bodies, obs) for j in range(k)])

    templates = [m.to_heterodata(o[j]) for m, o in zip(bodies, obs) for j in range(k)]
    gb = model.cache.get([(m, k) for m in bodies])

    with torch.no_grad():
        t_pyg_graphs = median_ms(build_pyg, args.reps)
        t_collate = median_ms(lambda: Batch.from_data_list(templates), args.reps)
        t_fill = median_ms(lambda: gb.node_features(obs), args.reps * 10)
        data = build_pyg()
        t_fwd_pyg = median_ms(lambda: model.forward_heterodata(data, obs, tasks), args.reps)
        t_fwd = median_ms(lambda: model(obs, tasks), args.reps)
        t_a, t_b = interleaved_ms(
            lambda: model.forward_heterodata(build_pyg(), obs, tasks), lambda: model(obs, tasks), args.reps
        )
        t_a2 = median_ms(lambda: model.forward_heterodata(Batch.from_data_list(templates), obs, tasks), args.reps)
        t_fwd_nopolicy_value = median_ms(lambda: model(obs, tasks, with_value=False), args.reps)
        mlp = build_model(ModelConfig(kind="mlp"), bodies)
        t_mlp = median_ms(lambda: mlp(obs, tasks), args.reps)

    rows = [
        ("(a) per-env to_heterodata + from_data_list + forward", t_a),
        ("(a') from_data_list of prebuilt per-env graphs + forward", t_a2),
        ("(b) fill cached GraphBatch + forward (model(obs, tasks))", t_b),
        ("construction: per-env to_heterodata + from_data_list", t_pyg_graphs),
        ("construction: from_data_list of prebuilt graphs", t_collate),
        ("construction: fill cached GraphBatch (index gathers)", t_fill),
        ("forward on a PyG batch (plans rebuilt per call)", t_fwd_pyg),
        ("forward, cached (incl. fill), with value MLPs", t_fwd),
        ("forward, cached (incl. fill), policy only", t_fwd_nopolicy_value),
        ("reference: 'mlp' kind 64-64 forward, same observations", t_mlp),
    ]
    print(f"{'per rollout step (no grad)':60s} {'ms':>9s}")
    for name, t in rows:
        print(f"{name:60s} {t:9.3f}")

    # ---------------------------------------------------------------- PPO minibatch: 2048 mixed samples
    rng = np.random.default_rng(0)
    cache: GraphBatchCache = model.cache
    B = 2048

    def random_counts():
        return np.bincount(rng.integers(0, len(bodies), size=B), minlength=len(bodies)).tolist()

    def build_only():
        groups = [(cache.body(m), c) for m, c in zip(bodies, random_counts())]
        g = GraphBatch.build(groups)
        model.policy_net._plan(g, model.policy_net.updated[0])
        model.policy_net._plan(g, model.policy_net.updated[-1])

    t_build = median_ms(build_only, args.reps)
    counts = random_counts()
    mb_obs = [torch.randn(c, m.obs_dim) for m, c in zip(bodies, counts)]
    mb_act = [torch.randn(c, m.act_dim) for m, c in zip(bodies, counts)]

    def fwd_bwd(net):
        def run():
            model.cache._batches.clear()  # every minibatch has new group sizes: structure built each time
            out = net(mb_obs, tasks)
            loss = sum(
                -gaussian_log_prob(mu, ls, a).mean() + v.pow(2).mean() - 0.01 * gaussian_entropy(ls)
                for mu, ls, a, v in zip(out.mean, out.log_std, mb_act, out.value)
            )
            net.zero_grad(set_to_none=True)
            loss.backward()

        return run

    t_fb = median_ms(fwd_bwd(model), max(5, args.reps // 3), warmup=2)
    t_fb_mlp = median_ms(fwd_bwd(mlp), args.reps, warmup=2)
    print(f"\n{'PPO minibatch of 2048 random (body, time) samples':60s} {'ms':>9s}")
    print(f"{'structure by offset arithmetic (GraphBatch.build + plans)':60s} {t_build:9.3f}")
    print(f"{'NerveNet forward + backward (incl. build)':60s} {t_fb:9.3f}")
    print(f"{'reference: mlp kind forward + backward':60s} {t_fb_mlp:9.3f}")

    # ---------------------------------------------------------------- (b) vs envs per body
    print(f"\n{'(b) fill + forward vs envs per body':40s} {'graphs':>7s} {'ms':>9s} {'us/graph':>9s}")
    with torch.no_grad():
        for n in (1, 4, 16, 64):
            o = [torch.randn(n, m.obs_dim) for m in bodies]
            t = median_ms(lambda o=o: model(o, tasks), args.reps)
            g = n * len(bodies)
            print(f"{'envs per body = ' + str(n):40s} {g:7d} {t:9.3f} {1e3 * t / g:9.1f}")

    print(f"\nspeedup_vs_from_data_list={t_a / t_b:.2f}")


if __name__ == "__main__":
    main()

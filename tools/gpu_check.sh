#!/usr/bin/env bash
# The device checks of train.device=cuda, for a machine with one CUDA GPU and about 16 cores (about
# 6 minutes, at most about 9 by the steps' time limits). Not run on CPU-only machines: there is nothing
# there for it to check that tests/test_device.py does not (it runs on torch's meta device).
#
#   bash tools/gpu_check.sh                 # writes under ${OUT:-/tmp/gpu_check}
#   PYTHON=/path/to/python bash tools/gpu_check.sh
#
# Steps (each under its own time limit; a failed step does not stop the others, the exit status says
# whether any failed; $OUT/summary.txt lists each step's status and seconds):
#   1. tests/test_device.py (meta device; the CPU forward bit for bit against PyG's batch);
#   2. cuda_check: every model kind on the GPU against the CPU on the same weights and observations
#      (forward, and the PPO loss and its gradients: the GPU runs the PyTorch reference, the CPU the
#      fused C++ kernels), no host→device copy in a warm forward (CUDA profiler), and one full
#      PPOUpdater.update on the GPU;
#   3. a short `mtnerve train` of configs/nervenet_multitask.yaml with train.device=cuda (2 iterations);
#   4. `mtnerve eval` of its checkpoint with no GPU visible (CUDA_VISIBLE_DEVICES=, the CPU);
#   5. tools/bench_scaling.py for K = 1, 2, 4, 8, 16 ranks beside one process and the CUDA update.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/gpu_check}
mkdir -p "$OUT"
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
export WANDB_MODE=disabled MUJOCO_GL=egl
FAILED=0
: >"$OUT/summary.txt"

step() {  # step NAME SECONDS COMMAND...: run COMMAND under a time limit, output to $OUT/NAME.log
    local name=$1 limit=$2
    shift 2
    local t0=$SECONDS
    timeout --kill-after=10 "$limit" "$@" >"$OUT/$name.log" 2>&1
    local rc=$?
    local line="$name: rc=$rc, $((SECONDS - t0)) s"
    [ "$rc" = 124 ] && line="$line (timed out after $limit s)"
    echo "$line" | tee -a "$OUT/summary.txt"
    tail -n 5 "$OUT/$name.log"
    [ "$rc" = 0 ] || FAILED=1
}

{
    echo "host: $(hostname), $(nproc) cores"
    "$PY" -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda, "gpu",
              torch.cuda.get_device_name() if torch.cuda.is_available() else None)'
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
} | tee "$OUT/machine.txt"

# 1. The device tests.
step device_tests 100 "$PY" -m pytest -q -p no:cacheprovider tests/test_device.py

# 2. Numbers on the GPU against the CPU.
cat >"$OUT/cuda_check.py" <<'EOF'
import copy

import torch

from mtnerve.config import config_from_dict
from mtnerve.envs.group import task_morphologies
from mtnerve.models import ModelConfig, build_model
from mtnerve.models.base import gaussian_log_prob
from mtnerve.ppo import PPOUpdater, TaskBatch, ppo_loss
from mtnerve.ppo.ppo import Minibatch

cuda = torch.device("cuda")
cfg = config_from_dict({"env": {"walkers": ["HalfHumanoid", "Hopper", "Horse", "Ostrich", "Wolf"]},
                        "ppo": {"epochs": 2, "minibatch_size": 320}, "wandb": {"mode": "disabled"}})
bodies = task_morphologies(cfg.env)
tasks = list(range(len(bodies)))
bad = []
for kind in ["nervenet", "treenet", "mlp", "mlp_sharing", "mlp_aggregation"]:
    torch.manual_seed(0)
    cpu_model = build_model(ModelConfig(kind=kind), bodies)
    gpu_model = copy.deepcopy(cpu_model).to(cuda)
    g = torch.Generator().manual_seed(1)
    obs = [torch.randn(64, m.obs_dim, generator=g) for m in bodies]
    obs_gpu = [o.to(cuda) for o in obs]
    with torch.no_grad():
        a, b = cpu_model(obs, tasks), gpu_model(obs_gpu, tasks)
        fwd = max((x - y.cpu()).abs().max().item() for x, y in zip(a.mean + a.value, b.mean + b.value))
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU,
                                                torch.profiler.ProfilerActivity.CUDA]) as prof:
            gpu_model(obs_gpu, tasks)  # warm: the structure and plans of these group sizes are cached
            torch.cuda.synchronize()
        h2d = sum(1 for e in prof.events() if "HtoD" in e.name)
        batches = []
        for i, (m, o) in enumerate(zip(bodies, obs)):
            act = a.mean[i] + torch.randn(o.shape[0], m.act_dim, generator=g) * a.log_std[i].exp()
            batches.append(TaskBatch(o, act, gaussian_log_prob(a.mean[i], a.log_std[i], act), a.value[i],
                                     torch.randn(o.shape[0], generator=g), torch.randn(o.shape[0], generator=g)))
    fields = ("obs", "actions", "logprobs", "values", "advantages", "returns")
    grads, losses = [], []
    for model, dev in ((cpu_model, "cpu"), (gpu_model, cuda)):
        mb = Minibatch(tasks, *([getattr(b, f).to(dev) for b in batches] for f in fields))
        model.zero_grad(set_to_none=True)
        loss, _ = ppo_loss(model, mb, cfg.ppo)
        loss.backward()
        losses.append(loss.item())
        grads.append(torch.cat([p.grad.reshape(-1).cpu() for p in model.parameters() if p.grad is not None]))
    grad = ((grads[0] - grads[1]).abs().max() / grads[0].abs().max().clamp(min=1e-12)).item()
    torch.manual_seed(2)
    stats = PPOUpdater(gpu_model, cfg.ppo).update([TaskBatch(*(getattr(b, f).to(cuda) for f in fields)) for b in batches])
    ok = fwd < 1e-4 and h2d == 0 and abs(losses[0] - losses[1]) < 1e-4 and grad < 1e-3 and all(
        v == v for v in stats.values())
    print(f"{kind:16s} forward max|cpu-gpu| {fwd:.2e}  warm-forward HtoD copies {h2d}  loss cpu {losses[0]:.6f} "
          f"gpu {losses[1]:.6f}  grad max rel diff {grad:.2e}  update on GPU: policy_loss {stats['policy_loss']:.4f} "
          f"grad_norm {stats['grad_norm']:.3f}  {'ok' if ok else 'FAILED'}", flush=True)
    if not ok:
        bad.append(kind)
raise SystemExit(f"failed: {bad}" if bad else 0)
EOF
step cuda_check 75 "$PY" "$OUT/cuda_check.py"

# 3. A short training run with the update on the GPU (8 envs x 5 walkers x 256 steps = 10240 per iteration).
rm -rf "$OUT/train_cuda"
step train_cuda 120 "$PY" -m mtnerve train --config configs/nervenet_multitask.yaml --run-dir "$OUT/train_cuda" \
    --total-steps 20480 train.device=cuda train.progress=false train.checkpoint_every=1 wandb.mode=disabled
grep -h '"global_step"' "$OUT/train_cuda/metrics.jsonl" 2>/dev/null | cut -c1-300

# 4. Its checkpoint evaluated on the CPU, no GPU visible.
step eval_cpu 45 env CUDA_VISIBLE_DEVICES= "$PY" -m mtnerve eval --checkpoint "$OUT/train_cuda" \
    --env mtnerve/Walker-Hopper-v0 --episodes 2

# 5. Data-parallel scaling on the cores, and the CUDA update beside the CPU's. Shorter iterations than the
#    config's (64 steps per env: 16 envs x 5 walkers x 64 = 5120 env steps), 4 per run, the first left out.
step bench_scaling 200 "$PY" tools/bench_scaling.py --ranks 1 2 4 8 16 --steps 20480 ppo.steps_per_env=64

echo "outputs under $OUT; failed steps: $FAILED" | tee -a "$OUT/summary.txt"
exit "$FAILED"

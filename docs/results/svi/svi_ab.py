"""The SVI step of 1383d68 beside the current one, in one process, interleaved step by step.

"before" rebuilds 1383d68's step inside this code: AutoNormal guides (an auxiliary Normal and a
Delta site per latent), the multi-tensor Adam (``foreach``) and the broadcast-matmul forward of
the nets; "after" is the code as it is (LatentGuide, fused Adam, member-major rows). Both train
the family's cpu-preset structured model on the same minibatches of random transitions.

    python docs/results/svi/svi_ab.py [ENV] [STEPS]
"""

import statistics
import sys
import time

import torch
import torch.nn.functional as F
from pyro.infer.autoguide import AutoNormal

from ghp_pyro import nets
from ghp_pyro import optim as adam_kernels
from ghp_pyro.buffer import ReplayBuffer
from ghp_pyro.config import preset
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Trainer
from ghp_pyro.models import Structured


def broadcast_forward(net, inputs, latent=None):
    """GaussianEnsemble.forward as of 1383d68: matmuls broadcast over [..., E, N, d]."""
    x = torch.cat(tuple(inputs), -1) if len(inputs) > 1 else inputs[0]
    x = (x - net.input_loc) / net.input_scale
    w_x, w_z, b = net.first_layer()
    h = torch.matmul(x, w_x) + b
    if net.latent_dim:
        h = h + torch.matmul(latent, w_z)
    h = F.silu(h)
    for layer in net.layers[1:]:
        h = F.silu(layer(h))
    out = net.head(h)
    if not net.heteroscedastic:
        d = net.output_dim
        out = torch.cat((out[..., :d], net.head.bias[..., d:].expand_as(out[..., d:])), -1)
    return net.head_to_gaussian(out)


def main(env: str = "cartpole-swingup", steps: int = 150) -> None:
    family = get_family(env)
    tasks = family.splits()["train"]
    probe = family.make_env(tasks[0])
    ds, da = probe.observation_space.shape[0], probe.action_space.shape[0]
    buffer = ReplayBuffer(family, tasks)
    for t in tasks:
        buffer.add(t, torch.randn(2000, ds), torch.rand(2000, da) * 2 - 1,
                   torch.randn(2000, ds), torch.randn(2000))
    cfg = preset(env, "cpu")
    forwards = {"before": broadcast_forward, "after": nets.GaussianEnsemble.forward}
    fused = adam_kernels._has_fused_adam
    kernels = {"before": lambda p: False, "after": fused}
    svis = {}
    for name in ("before", "after"):
        structure = Structured(family, tasks, ds, da, cfg.model, name=name)
        if name == "before":
            structure.guide = AutoNormal(structure.model, init_scale=cfg.model.guide_init_scale)
            structure._setup_guides()
        trainer = Trainer(structure, cfg.train.lr, cfg.train.weight_decay,
                          cfg.train.num_particles)
        svis[name] = trainer.svi_for(len(buffer))
    boot = buffer.bootstrap(cfg.model.ensemble_size)
    batches = [buffer.batch(boot, torch.randint(0, len(buffer), (256,))) for _ in range(8)]

    def step(name, batch):
        nets.GaussianEnsemble.forward = forwards[name]
        adam_kernels._has_fused_adam = kernels[name]  # read when the optimizer is built
        svis[name].step(batch)

    for name in svis:
        step(name, batches[0])
    times = {name: [] for name in svis}
    for i in range(steps):
        order = ("before", "after") if i % 2 == 0 else ("after", "before")
        for name in order:
            t = time.perf_counter()
            step(name, batches[i % len(batches)])
            times[name].append(time.perf_counter() - t)
    medians = {k: statistics.median(v[10:]) for k, v in times.items()}
    print(f"{env}, {torch.get_num_threads()} threads, {steps} steps each")
    for name, m in medians.items():
        print(f"{name:7s} median {1e3 * m:6.2f} ms")
    print(f"speedup {medians['before'] / medians['after']:.3f}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "cartpole-swingup",
         int(sys.argv[2]) if len(sys.argv) > 2 else 150)

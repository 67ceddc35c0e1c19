"""How the learner computes SAC's mathematics (`sac.py`): the plain way, or fast.

The learner is the bottleneck on a 2-core CPU, so its speed-ups sit behind `LearnerOptions`:
- plain: fp32, two separate critic MLPs, one Adam over every parameter, dense first layers;
- fast: the twin critics as one ensemble (a batched matmul), one fused Adam per network,
  bf16 autocast where the hardware has bf16 matmuls, and the first layer applied to the
  sparse look-ahead inputs as a sum of the weight columns of their non-zero entries
  (`layers.py`). Under torch.compile (long runs) the first layer is one dense matmul
  instead: on AMX that beats gathering non-zeros.

Both compute the same function, and the learner's saved state is the same in either
layout (`learner_state.py`); `tests/test_sac.py` checks both.
"""

from dataclasses import dataclass
from typing import Dict

import torch

from cantabile_core.rl.layers import InputLayer


@dataclass
class LearnerOptions:
    """How the same mathematics is computed."""

    fused_critic: bool = True
    """critics as one ensemble (batched matmul) instead of two MLPs"""
    separate_optimizers: bool = True
    """one fused Adam per network instead of one over all parameters"""
    bf16: bool = True
    """bf16 autocast for matmuls; losses stay fp32. Pays only where `native_bf16` holds
    (AMX on recent Xeons): the trainer decides it per run (`TrainConfig.bf16`)"""
    sparse_first_layer: bool = True
    """first layer on the sparse look-ahead inputs as a sum of weight columns (eager only)"""
    compile: bool = False
    """torch.compile the two loss computations (fuses the bf16 casts, GELUs and norms).
    It costs about half a minute of compiling per process, so it pays only on long runs.
    The compiled learner multiplies its first layer densely (one bf16 AMX matmul on fixed
    shapes beats gathering the look-ahead's non-zeros there), so it ignores
    `sparse_first_layer`. The saved learner state does not depend on the layout."""

    @property
    def sparse_layout(self) -> bool:
        return self.sparse_first_layer and not self.compile

    @classmethod
    def plain(cls) -> "LearnerOptions":
        return cls(fused_critic=False, separate_optimizers=False, bf16=False, sparse_first_layer=False)


def optimizers(options: LearnerOptions, device: torch.device, actor, critic, log_alpha, config) -> Dict[str, torch.optim.Optimizer]:
    """Adam over the actor, the critics and log alpha, by name (the names key the saved
    moments): one fused Adam per network, or one Adam over all three (plain)."""
    if options.separate_optimizers:
        fused = device.type in ("cpu", "cuda")
        return {"actor": torch.optim.Adam(actor.parameters(), lr=config.actor_lr, fused=fused),
                "critic": torch.optim.Adam(critic.parameters(), lr=config.critic_lr, fused=fused),
                "alpha": torch.optim.Adam([log_alpha], lr=config.temperature_lr)}
    return {"all": torch.optim.Adam([{"params": list(actor.parameters()), "lr": config.actor_lr},
                                     {"params": list(critic.parameters()), "lr": config.critic_lr},
                                     {"params": [log_alpha], "lr": config.temperature_lr}])}


def step(optimizers: Dict[str, torch.optim.Optimizer], which: str, loss: torch.Tensor) -> None:
    """One gradient step on `loss` for the critic, or for the actor and temperature.

    Each loss reaches only its own parameters (targets under no_grad, the critic frozen
    for the actor loss), so the plain single Adam steps exactly those."""
    opts = ([optimizers["all"]] if "all" in optimizers else
            [optimizers["critic"]] if which == "critic" else [optimizers["actor"], optimizers["alpha"]])
    for opt in opts:
        opt.zero_grad(set_to_none=True)
    loss.backward()
    for opt in opts:
        opt.step()


def autocast(options: LearnerOptions, device: torch.device):
    """bf16 autocast for the matmuls, or none."""
    if options.bf16:
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return torch.autocast(device.type, enabled=False)


def compiled(networks, *losses):
    """The loss functions under torch.compile, the networks' first layers switched to one
    dense matmul (`LearnerOptions.compile`)."""
    for layer in (m for net in networks for m in net.modules()):
        if isinstance(layer, InputLayer):
            layer.learner_form = True
    return tuple(torch.compile(loss) for loss in losses)

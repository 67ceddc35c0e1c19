"""Soft Actor-Critic in PyTorch, written to read top to bottom.

Actor: a 3-layer MLP (256 GELU units per layer) giving the mean and log-std of a Gaussian,
squashed by tanh into the action box. With u ~ N(mu, sigma) and a = tanh(u) (rescaled to
[low, high]), the log-probability carries the change-of-variables correction

    log pi(a|s) = log N(u; mu, sigma) - sum_i log(1 - tanh(u_i)^2 + eps) - sum_i log(scale_i).

Critics: twin Q-networks (an ensemble of 2, each a 3-layer 256-unit GELU MLP on [s, a]),
with Polyak-averaged targets. Temperature alpha is tuned automatically toward a target
entropy of -|A|/2. Losses:

    y        = r + gamma * d * (min_j Q'_j(s', a') - alpha * log pi(a'|s')),  a' ~ pi(.|s')
    L_Q      = sum_j mean (Q_j(s, a) - y)^2
    L_pi     = mean (alpha * log pi(a~|s) - mean_j Q_j(s, a~)),               a~ ~ pi(.|s)
    L_alpha  = mean (-log alpha * (log pi(a~|s) + H_target))

`d` is 0 only on a true termination; the end of a song is a truncation and bootstraps.

Speed (the learner is the bottleneck on a 2-core CPU) sits behind `LearnerOptions`:
the plain version (fp32, two separate critic MLPs, one Adam over everything, dense
first layers) and the fast one (an ensemble critic as one batched matmul, fused Adam per
network, bf16 autocast where the hardware has bf16 matmuls, and the first layer applied
to the sparse look-ahead inputs as a sum of the weight columns of their non-zero entries)
compute the same function (the fast layers are in `layers.py`); `tests/test_sac.py`
checks they agree. Under torch.compile
(long runs) the first layer is one dense matmul instead: on AMX that beats gathering
non-zeros, and the learner's saved state is the same in either layout.
"""

import math
from dataclasses import asdict, dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cantabile_core import learner_state
from cantabile_core.layers import EnsembleLayerNorm, EnsembleLinear, InputLayer, ObservationSplit

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # keeps exp(log_std) in a numerically sane range.
TANH_EPS = 1e-6  # guards log(1 - tanh^2) at the box edges.


@dataclass
class SACConfig:
    """SAC hyper-parameters; defaults are the method's."""

    hidden_dim: int = 256
    """units per hidden layer (actor and critics)"""
    num_layers: int = 3
    """hidden layers per network"""
    actor_lr: float = 3e-4
    """actor learning rate"""
    critic_lr: float = 3e-4
    """critic learning rate"""
    temperature_lr: float = 3e-4
    """entropy-temperature learning rate"""
    batch_size: int = 256
    """transitions per update"""
    replay_capacity: int = 1_000_000
    """replay buffer size"""
    discount: float = 0.8
    """gamma: RoboPianist's tasks are short-horizon"""
    polyak: float = 0.005
    """target-network averaging rate tau"""
    init_temperature: float = 1.0
    """initial alpha"""
    target_entropy_scale: float = 0.5
    """target entropy = -scale * |A|"""
    critic_layer_norm: bool = True
    """LayerNorm after each critic hidden layer (robopianist-rl's DroQ-style critics)"""
    warmup_steps: int = 5_000
    """steps of uniform random actions before learning starts"""

    def to_dict(self) -> dict:
        return asdict(self)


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


# --- Networks ------------------------------------------------------------------------


class MLP(nn.Module):
    """`members` independent MLPs evaluated as one batched computation."""

    def __init__(self, obs_dim, extra_dim, out_dim, config: SACConfig, members, split, layer_norm):
        super().__init__()
        h = config.hidden_dim
        self.input = InputLayer(obs_dim, extra_dim, h, members, split)
        self.hidden = nn.ModuleList(EnsembleLinear(h, h, members) for _ in range(config.num_layers - 1))
        self.norms = nn.ModuleList(EnsembleLayerNorm(h, members) for _ in range(config.num_layers)) if layer_norm else None
        self.output = EnsembleLinear(h, out_dim, members)

    def forward(self, obs, extra=None) -> torch.Tensor:
        x = self.input(obs, extra)
        layers = [None] + list(self.hidden)
        for i, layer in enumerate(layers):
            if layer is not None:
                x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = F.gelu(x)
        return self.output(x)


# --- Actor and critics ---------------------------------------------------------------


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy over the box [low, high]."""

    def __init__(self, obs_dim, act_dim, low, high, config: SACConfig, split=None, extra_dim: int = 0):
        super().__init__()
        self.net = MLP(obs_dim, extra_dim, 2 * act_dim, config, 1, split, layer_norm=False)
        self.register_buffer("scale", torch.as_tensor((np.asarray(high) - np.asarray(low)) / 2.0, dtype=torch.float32))
        self.register_buffer("center", torch.as_tensor((np.asarray(high) + np.asarray(low)) / 2.0, dtype=torch.float32))

    def distribution(self, obs, extra=None) -> Tuple[torch.Tensor, torch.Tensor]:
        out = self.net(obs, extra)[0].float()
        mu, log_std = out.chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs, extra=None) -> Tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.distribution(obs, extra)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        squashed = torch.tanh(u)
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - squashed.pow(2) + TANH_EPS).sum(-1) - torch.log(self.scale).sum()
        return squashed * self.scale + self.center, log_prob

    def mean_action(self, obs, extra=None) -> torch.Tensor:
        mu, _ = self.distribution(obs, extra)
        return torch.tanh(mu) * self.scale + self.center


class Critics(nn.Module):
    """Twin Q-networks on [s, x] with x = a (or [a_base, a] for a residual): one ensemble
    module, or two plain MLPs (the plain path)."""

    def __init__(self, obs_dim, action_dim, config: SACConfig, split=None, fused=True, members=2):
        super().__init__()
        self.fused = fused
        layer_norm = config.critic_layer_norm
        if fused:
            self.nets = nn.ModuleList([MLP(obs_dim, action_dim, 1, config, members, split, layer_norm)])
        else:
            self.nets = nn.ModuleList(MLP(obs_dim, action_dim, 1, config, 1, None, layer_norm) for _ in range(members))

    def forward(self, obs, action) -> torch.Tensor:
        """Returns Q values (members, B)."""
        if self.fused:
            return self.nets[0](obs, action)[..., 0].float()
        return torch.cat([net(obs, action)[..., 0] for net in self.nets], dim=0).float()


# --- The learner ---------------------------------------------------------------------


def _critic_input(extra: Optional[torch.Tensor], action: torch.Tensor) -> torch.Tensor:
    """x = a, or [a_base, a] for a residual."""
    return action if extra is None else torch.cat([extra, action], dim=1)


@dataclass
class Batch:
    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    discount: torch.Tensor  # gamma * (1 - terminated)
    next_obs: torch.Tensor
    extra: Optional[torch.Tensor] = None  # base action (residual learning), or None
    next_extra: Optional[torch.Tensor] = None


class SACLearner:
    """Owns the networks and optimisers; `update(batch)` is one SAC step."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        low,
        high,
        config: Optional[SACConfig] = None,
        options: Optional[LearnerOptions] = None,
        sparse_columns: Sequence[int] = (),
        extra_dim: int = 0,
        device: str = "cpu",
        seed: int = 0,
    ):
        self.config = config if config is not None else SACConfig()
        self.options = options if options is not None else LearnerOptions()
        self.device = torch.device(device)
        torch.manual_seed(seed)
        self.extra_dim = extra_dim
        self.split = (ObservationSplit(obs_dim, sparse_columns, device)
                      if (self.options.sparse_layout and len(sparse_columns)) else None)
        fused = self.options.fused_critic
        self.actor = Actor(obs_dim, act_dim, low, high, self.config, self.split, extra_dim).to(self.device)
        self.critic = Critics(obs_dim, extra_dim + act_dim, self.config, self.split, fused).to(self.device)
        self.target_critic = Critics(obs_dim, extra_dim + act_dim, self.config, self.split, fused).to(self.device)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        if self.options.compile:
            for layer in (m for net in (self.actor, self.critic, self.target_critic) for m in net.modules()):
                if isinstance(layer, InputLayer):
                    layer.learner_form = True
        self.log_alpha = torch.tensor(math.log(self.config.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = -self.config.target_entropy_scale * act_dim
        self._build_optimizers()
        self.updates = 0
        self._critic_loss, self._actor_loss = self._critic_loss_eager, self._actor_loss_eager
        if self.options.compile:
            self._critic_loss = torch.compile(self._critic_loss_eager)
            self._actor_loss = torch.compile(self._actor_loss_eager)

    def _build_optimizers(self) -> None:
        cfg = self.config
        fused = self.options.separate_optimizers and self.device.type in ("cpu", "cuda")
        if self.options.separate_optimizers:
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=fused)
            self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=fused)
            self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.temperature_lr)
            self.optimizers = {"actor": self.actor_opt, "critic": self.critic_opt, "alpha": self.alpha_opt}
        else:
            self.all_opt = torch.optim.Adam(
                [
                    {"params": list(self.actor.parameters()), "lr": cfg.actor_lr},
                    {"params": list(self.critic.parameters()), "lr": cfg.critic_lr},
                    {"params": [self.log_alpha], "lr": cfg.temperature_lr},
                ]
            )
            self.optimizers = {"all": self.all_opt}

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def _autocast(self):
        if self.options.bf16:
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return torch.autocast(self.device.type, enabled=False)

    def _inputs(self, obs: torch.Tensor):
        if self.split is None:
            return obs
        return self.split.split(obs)

    def _critic_loss_eager(self, obs_in, action, reward, discount, next_in, extra, next_extra, alpha):
        with self._autocast():
            with torch.no_grad():
                next_action, next_log_prob = self.actor.sample(next_in, next_extra)
                target_q = self.target_critic(next_in, _critic_input(next_extra, next_action)).min(dim=0).values
                y = reward + discount * (target_q - alpha * next_log_prob)
            q = self.critic(obs_in, _critic_input(extra, action))
            return ((q - y.unsqueeze(0)) ** 2).mean(dim=1).sum(), q.detach().mean()

    def _actor_loss_eager(self, obs_in, extra, alpha, log_alpha):
        with self._autocast():
            action, log_prob = self.actor.sample(obs_in, extra)
            q_pi = self.critic(obs_in, _critic_input(extra, action)).mean(dim=0)
            actor_loss = (alpha * log_prob - q_pi).mean()
        alpha_loss = -(log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        return actor_loss, alpha_loss, log_prob.detach()

    def update(self, batch: Batch) -> Dict[str, float]:
        alpha = self.alpha.detach()
        obs_in, next_in = self._inputs(batch.obs), self._inputs(batch.next_obs)
        critic_loss, q_mean = self._critic_loss(obs_in, batch.action, batch.reward, batch.discount, next_in,
                                                batch.extra, batch.next_extra, alpha)
        self._step("critic", critic_loss)

        self.critic.requires_grad_(False)
        actor_loss, alpha_loss, log_prob = self._actor_loss(obs_in, batch.extra, alpha, self.log_alpha)
        self.critic.requires_grad_(True)
        self._step("actor", actor_loss, alpha_loss)

        with torch.no_grad():
            critic_params = list(self.critic.parameters())
            torch._foreach_lerp_(list(self.target_critic.parameters()), critic_params, self.config.polyak)
        self.updates += 1
        return {
            "losses/qf_loss": float(critic_loss.detach()),
            "losses/actor_loss": float(actor_loss.detach()),
            "losses/alpha_loss": float(alpha_loss.detach()),
            "losses/qf_values": float(q_mean),
            "losses/alpha": float(alpha),
            "losses/entropy": float(-log_prob.mean()),
        }

    def _step(self, which: str, loss: torch.Tensor, alpha_loss: Optional[torch.Tensor] = None) -> None:
        # Each loss reaches only its own parameters (targets under no_grad, the critic
        # frozen for the actor loss), so the plain single Adam steps exactly those.
        if self.options.separate_optimizers:
            opts = [self.critic_opt] if which == "critic" else [self.actor_opt, self.alpha_opt]
        else:
            opts = [self.all_opt]
        for opt in opts:
            opt.zero_grad(set_to_none=True)
        (loss if alpha_loss is None else loss + alpha_loss).backward()
        for opt in opts:
            opt.step()

    # Acting.

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool, extra: Optional[np.ndarray] = None) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        e = None if extra is None else torch.as_tensor(extra, dtype=torch.float32, device=self.device).unsqueeze(0)
        if deterministic:
            return self.actor.mean_action(o, e)[0].cpu().numpy()
        return self.actor.sample(o, e)[0][0].cpu().numpy()

    # State (learner_state.py).

    def _modules(self) -> Dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "target_critic": self.target_critic}

    def _owners(self) -> Dict[int, Tuple[str, str]]:
        """id(parameter) -> (network, parameter name)."""
        owners = {id(p): (prefix, name) for prefix, m in self._modules().items() for name, p in m.named_parameters()}
        owners[id(self.log_alpha)] = ("log_alpha", "")
        return owners

    def state_tensors(self) -> Dict[str, torch.Tensor]:
        """Every tensor needed to resume (`learner_state.state_tensors`)."""
        return learner_state.state_tensors(self)

    def load_state_tensors(self, tensors: Dict[str, torch.Tensor]) -> None:
        learner_state.load_state_tensors(self, tensors)

"""Soft Actor-Critic in PyTorch, to read top to bottom like CleanRL's `sac_continuous_action.py`.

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
How it is computed fast is `speed.py`'s business; its resumable state, `learner_state.py`'s.
"""

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from cantabile_core.rl import speed
from cantabile_core.rl.layers import MLP, ObservationSplit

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


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy over the box [low, high]."""

    def __init__(self, obs_dim, act_dim, low, high, config: SACConfig, split=None, extra_dim: int = 0):
        super().__init__()
        self.net = MLP(obs_dim, extra_dim, 2 * act_dim, config.hidden_dim, config.num_layers, 1, split, layer_norm=False)
        self.register_buffer("scale", torch.as_tensor((np.asarray(high) - np.asarray(low)) / 2.0, dtype=torch.float32))
        self.register_buffer("center", torch.as_tensor((np.asarray(high) + np.asarray(low)) / 2.0, dtype=torch.float32))

    def distribution(self, obs, extra=None) -> Tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(obs, extra)[0].float().chunk(2, dim=-1)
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
        net = lambda n, s: MLP(obs_dim, action_dim, 1, config.hidden_dim, config.num_layers, n, s, config.critic_layer_norm)
        self.nets = nn.ModuleList([net(members, split)] if fused else [net(1, None) for _ in range(members)])

    def forward(self, obs, x) -> torch.Tensor:
        """Q values, (members, B)."""
        return torch.cat([net(obs, x)[..., 0] for net in self.nets], dim=0).float()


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

    def __init__(self, obs_dim: int, act_dim: int, low, high, config: Optional[SACConfig] = None,
                 options: Optional[speed.LearnerOptions] = None, sparse_columns: Sequence[int] = (),
                 extra_dim: int = 0, device: str = "cpu", seed: int = 0):
        self.config = config if config is not None else SACConfig()
        self.options = options if options is not None else speed.LearnerOptions()
        self.device = torch.device(device)
        torch.manual_seed(seed)
        self.split = (ObservationSplit(obs_dim, sparse_columns, device)
                      if (self.options.sparse_layout and len(sparse_columns)) else None)
        critics = lambda: Critics(obs_dim, extra_dim + act_dim, self.config, self.split, self.options.fused_critic)
        self.actor = Actor(obs_dim, act_dim, low, high, self.config, self.split, extra_dim).to(self.device)
        self.critic, self.target_critic = critics().to(self.device), critics().to(self.device)
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.target_critic.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(self.config.init_temperature), device=self.device, requires_grad=True)
        self.target_entropy = -self.config.target_entropy_scale * act_dim
        self.optimizers = speed.optimizers(self.options, self.device, self.actor, self.critic, self.log_alpha, self.config)
        self.updates = 0
        self._critic_loss, self._actor_loss = self.critic_loss, self.actor_loss
        if self.options.compile:
            self._critic_loss, self._actor_loss = speed.compiled((self.actor, self.critic, self.target_critic),
                                                                 self.critic_loss, self.actor_loss)

    def inputs(self, obs: torch.Tensor):
        """The observation as the first layers take it (split into dense and sparse parts)."""
        return obs if self.split is None else self.split.split(obs)

    def critic_loss(self, obs, action, reward, discount, next_obs, extra, next_extra, alpha):
        """L_Q, and the mean Q (logged)."""
        with speed.autocast(self.options, self.device):
            with torch.no_grad():
                next_action, next_log_prob = self.actor.sample(next_obs, next_extra)
                target_q = self.target_critic(next_obs, _critic_input(next_extra, next_action)).min(dim=0).values
                y = reward + discount * (target_q - alpha * next_log_prob)
            q = self.critic(obs, _critic_input(extra, action))
            return ((q - y.unsqueeze(0)) ** 2).mean(dim=1).sum(), q.detach().mean()

    def actor_loss(self, obs, extra, alpha, log_alpha):
        """L_pi, L_alpha, and log pi of the sampled actions."""
        with speed.autocast(self.options, self.device):
            action, log_prob = self.actor.sample(obs, extra)
            q_pi = self.critic(obs, _critic_input(extra, action)).mean(dim=0)
            actor_loss = (alpha * log_prob - q_pi).mean()
        alpha_loss = -(log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        return actor_loss, alpha_loss, log_prob.detach()

    def update(self, batch: Batch) -> Dict[str, float]:
        alpha = self.log_alpha.exp().detach()
        obs, next_obs = self.inputs(batch.obs), self.inputs(batch.next_obs)
        qf_loss, q_mean = self._critic_loss(obs, batch.action, batch.reward, batch.discount, next_obs,
                                            batch.extra, batch.next_extra, alpha)
        speed.step(self.optimizers, "critic", qf_loss)

        self.critic.requires_grad_(False)
        actor_loss, alpha_loss, log_prob = self._actor_loss(obs, batch.extra, alpha, self.log_alpha)
        self.critic.requires_grad_(True)
        speed.step(self.optimizers, "actor", actor_loss + alpha_loss)

        with torch.no_grad():
            torch._foreach_lerp_(list(self.target_critic.parameters()), list(self.critic.parameters()), self.config.polyak)
        self.updates += 1
        return {"losses/qf_loss": float(qf_loss.detach()), "losses/actor_loss": float(actor_loss.detach()),
                "losses/alpha_loss": float(alpha_loss.detach()), "losses/qf_values": float(q_mean),
                "losses/alpha": float(alpha), "losses/entropy": float(-log_prob.mean())}

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool, extra: Optional[np.ndarray] = None) -> np.ndarray:
        o, e = (None if x is None else torch.as_tensor(x, dtype=torch.float32, device=self.device).unsqueeze(0)
                for x in (obs, extra))
        return (self.actor.mean_action(o, e)[0] if deterministic else self.actor.sample(o, e)[0][0]).cpu().numpy()

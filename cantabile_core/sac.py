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
compute the same function; `tests/test_sac.py` checks they agree. Under torch.compile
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

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def cpu_info(path: str = "/proc/cpuinfo") -> Dict[str, object]:
    """The first processor's model name and flags from a Linux cpuinfo file (empty where
    there is none)."""
    info: Dict[str, object] = {"model": None, "flags": []}
    try:
        with open(path) as cpuinfo:
            for line in cpuinfo:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and info["model"] is None:
                    info["model"] = value.strip()
                elif key == "flags":
                    info["flags"] = value.split()
                    break
    except OSError:
        pass
    return info


def native_bf16(device: torch.device, cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether bf16 matmuls run natively on `device`: a CUDA device that supports them, or
    a CPU with AMX or AVX512-BF16. Elsewhere autocast emulates bf16 and costs more than
    fp32: 198 against 95 ms per update on a Skylake Xeon without either."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return any(flag in cpu_info(cpuinfo)["flags"] for flag in BF16_CPU_FLAGS)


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


# --- Sparse-aware input layer --------------------------------------------------------


@dataclass
class SparseBatch:
    """An observation batch split into dense columns and the non-zeros of sparse ones."""

    dense: torch.Tensor  # (B, n_dense)
    indices: torch.Tensor  # (nnz,) column index within the sparse block
    values: torch.Tensor  # (nnz,)
    offsets: torch.Tensor  # (B,) start of each row in indices
    full: torch.Tensor  # (B, obs_dim), for the plain path
    sparse_block: torch.Tensor  # (B, n_sparse): the sparse columns, for the weight gradient


class ObservationSplit:
    """Which observation columns are sparse (look-ahead goals) and which dense."""

    def __init__(self, obs_dim: int, sparse_columns: Sequence[int], device: str = "cpu"):
        self.obs_dim = obs_dim
        sparse = np.zeros(obs_dim, dtype=bool)
        sparse[np.asarray(list(sparse_columns), dtype=np.int64)] = True
        self.sparse_idx = torch.as_tensor(np.flatnonzero(sparse), device=device)
        self.dense_idx = torch.as_tensor(np.flatnonzero(~sparse), device=device)

    def split(self, obs: torch.Tensor) -> SparseBatch:
        sparse = obs.index_select(1, self.sparse_idx)
        rows, cols = torch.nonzero(sparse, as_tuple=True)
        counts = torch.bincount(rows, minlength=obs.shape[0])
        offsets = torch.zeros(obs.shape[0], dtype=torch.long, device=obs.device)
        offsets[1:] = torch.cumsum(counts, 0)[:-1]
        return SparseBatch(obs.index_select(1, self.dense_idx), cols, sparse[rows, cols], offsets, obs, sparse)


class _SparseRows(torch.autograd.Function):
    """sum_j x_j W[j] over each row's non-zeros x_j (an embedding bag), with a backward
    that forms dL/dW = X^T dL/dY as one matmul on the block of sparse columns (bf16 under
    autocast) instead of the embedding bag's scatter-add, which costs ten times as much
    here. The look-ahead's entries are targets, never learned, so X gets no gradient."""

    @staticmethod
    def forward(ctx, obs: "SparseBatch", weight: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(obs.sparse_block)
        ctx.weight_dtype = weight.dtype
        ctx.low_precision = torch.is_autocast_enabled(weight.device.type)  # backward runs outside the autocast
        return F.embedding_bag(obs.indices, weight, obs.offsets, mode="sum", per_sample_weights=obs.values)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (block,) = ctx.saved_tensors
        if ctx.low_precision:
            block, grad = block.to(torch.bfloat16), grad.to(torch.bfloat16)
        return None, (block.t() @ grad.to(block.dtype)).to(ctx.weight_dtype)


class InputLayer(nn.Module):
    """y = W [s, x] + b for `members` networks at once.

    Without a split the weight is one (members, in, out) tensor. With a split, the dense
    columns (and x) keep a (members, n_dense + n_x, out) block, and the sparse columns a
    (n_sparse, members * out) table whose rows are summed, weighted by the non-zero
    inputs, in an embedding bag: sum_j x_j W[j], exact, and it skips the look-ahead's zeros.
    """

    learner_form = False
    """Dense layout only: multiply the observation and x separately, all members in one
    matmul. The same mathematics as [s, x] W, but the gradient skips the (B, obs_dim)
    input gradient nobody needs and the batch is not copied per member; it rounds
    differently, so only the learner's own networks use it, and acting networks
    (evaluation, the studio) keep the form the shipped results were computed with."""

    def __init__(self, obs_dim: int, extra_dim: int, out_dim: int, members: int, split: Optional[ObservationSplit]):
        super().__init__()
        self.members, self.out_dim, self.split, self.obs_dim = members, out_dim, split, obs_dim
        in_dim = obs_dim + extra_dim
        bound = 1.0 / math.sqrt(in_dim)
        full = torch.empty(members, in_dim, out_dim).uniform_(-bound, bound)
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim).uniform_(-bound, bound))
        if split is None:
            self.weight = nn.Parameter(full)
        else:
            self.dense_weight = nn.Parameter(torch.empty(members, in_dim - len(split.sparse_idx), out_dim))
            self.sparse_weight = nn.Parameter(torch.empty(len(split.sparse_idx), members * out_dim))
            self.load_full_weight(full)

    def join(self, dense: torch.Tensor, sparse: torch.Tensor) -> torch.Tensor:
        """(members, in, out) from the split layout's two blocks: of the weight, or of any
        tensor shaped like it (Adam's moments)."""
        n_dense = len(self.split.dense_idx)
        full = torch.empty(self.members, self.obs_dim + dense.shape[1] - n_dense, self.out_dim,
                           dtype=dense.dtype, device=dense.device)
        full[:, self.split.dense_idx] = dense[:, :n_dense]
        full[:, self.obs_dim :] = dense[:, n_dense:]
        full[:, self.split.sparse_idx] = sparse.view(-1, self.members, self.out_dim).permute(1, 0, 2)
        return full

    def part(self, full: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """The inverse of `join`: (dense block, sparse table)."""
        dense = torch.cat([full[:, self.split.dense_idx], full[:, self.obs_dim :]], dim=1)
        sparse = full[:, self.split.sparse_idx].permute(1, 0, 2).reshape(len(self.split.sparse_idx), -1)
        return dense, sparse

    def full_weight(self) -> torch.Tensor:
        """The (members, in, out) weight, whatever the layout."""
        if self.split is None:
            return self.weight.detach()
        return self.join(self.dense_weight.detach(), self.sparse_weight.detach())

    @torch.no_grad()
    def load_full_weight(self, full: torch.Tensor) -> None:
        if self.split is None:
            self.weight.copy_(full)
            return
        dense, sparse = self.part(full)
        self.dense_weight.copy_(dense)
        self.sparse_weight.copy_(sparse)

    def forward(self, obs, extra: Optional[torch.Tensor] = None) -> torch.Tensor:
        """obs: a tensor (B, obs_dim) or a SparseBatch; extra: (B, n_x). Returns (members, B, out)."""
        if self.split is not None:
            if not isinstance(obs, SparseBatch):
                obs = self.split.split(obs)
            inputs = obs.dense if extra is None else torch.cat([obs.dense, extra], dim=1)
            y = torch.matmul(inputs.unsqueeze(0), self.dense_weight) + self.bias
            bag = _SparseRows.apply(obs, self.sparse_weight)
            return y + bag.view(-1, self.members, self.out_dim).transpose(0, 1).to(y.dtype)
        x = obs.full if isinstance(obs, SparseBatch) else obs
        if self.learner_form:
            y = _members_matmul(x, self.weight[:, : self.obs_dim])
            if extra is not None:
                y = y + _members_matmul(extra, self.weight[:, self.obs_dim :])
            return y + self.bias
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        return torch.matmul(x.unsqueeze(0), self.weight) + self.bias


def _members_matmul(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x (B, n) times each member's w[m] (n, out), as one (B, n) x (n, m * out) matmul."""
    members, n, out = w.shape
    return (x @ w.permute(1, 0, 2).reshape(n, members * out)).view(-1, members, out).permute(1, 0, 2)


class EnsembleLinear(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, members: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)
        self.weight = nn.Parameter(torch.empty(members, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm with its own affine parameters for each ensemble member."""

    def __init__(self, dim: int, members: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(members, 1, dim))
        self.bias = nn.Parameter(torch.zeros(members, 1, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:]) * self.weight + self.bias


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


def copy_weights(source: nn.Module, target: nn.Module) -> None:
    """Copies weights between fused and plain, sparse and dense networks (same mathematics).

    Every parameter's leading dimension is the ensemble member, so members are
    concatenated or split along it; input layers go through their full (members, in, out) weight.
    """
    src_nets, dst_nets = _nets(source), _nets(target)
    with torch.no_grad():
        full = torch.cat([net.input.full_weight() for net in src_nets], 0)
        bias = torch.cat([net.input.bias for net in src_nets], 0)
        start = 0
        for net in dst_nets:
            n = net.input.members
            net.input.load_full_weight(full[start : start + n])
            net.input.bias.copy_(bias[start : start + n])
            start += n
        src_rest = [[p for name, p in net.named_parameters() if not name.startswith("input.")] for net in src_nets]
        dst_rest = [[p for name, p in net.named_parameters() if not name.startswith("input.")] for net in dst_nets]
        for slot_src, slot_dst in zip(zip(*src_rest), zip(*dst_rest)):
            value = torch.cat(list(slot_src), 0)
            start = 0
            for p in slot_dst:
                p.copy_(value[start : start + p.shape[0]])
                start += p.shape[0]


def export_actor_state(actor: "Actor") -> Dict[str, torch.Tensor]:
    """The actor's state in the plain dense layout, whatever layout it trains in."""
    state = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items() if not k.startswith("net.input.")}
    state["net.input.weight"] = actor.net.input.full_weight().cpu().clone()
    state["net.input.bias"] = actor.net.input.bias.detach().cpu().clone()
    return state


def _nets(module: nn.Module):
    return list(module.nets) if isinstance(module, Critics) else [module.net]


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

    # State.

    def _modules(self) -> Dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "target_critic": self.target_critic}

    def _owners(self) -> Dict[int, Tuple[str, str]]:
        """id(parameter) -> (network, parameter name)."""
        owners = {id(p): (prefix, name) for prefix, m in self._modules().items() for name, p in m.named_parameters()}
        owners[id(self.log_alpha)] = ("log_alpha", "")
        return owners

    def state_tensors(self) -> Dict[str, torch.Tensor]:
        """Every tensor needed to resume: networks, optimiser moments, temperature.

        The first layers (weights and their Adam moments) are stored in the plain
        (members, in, out) layout whatever layout this learner trains in, so a state saved
        by the eager (sparse) learner resumes in the compiled (dense) one and back.
        """
        out = {"state_format": torch.tensor([STATE_FORMAT])}
        for prefix, module in self._modules().items():
            for k, v in _join_inputs(module, module.state_dict()).items():
                out[f"{prefix}.{k}"] = v
        out["log_alpha"] = self.log_alpha.detach().reshape(1)
        owners, modules = self._owners(), self._modules()
        for opt_name, opt in self.optimizers.items():
            moments: Dict[str, Dict[str, Dict[str, torch.Tensor]]] = {}  # network -> moment -> {param: tensor}
            for group in opt.param_groups:
                for param in group["params"]:
                    prefix, name = owners[id(param)]
                    for k, v in opt.state.get(param, {}).items():
                        if k == "step":  # every parameter of one optimiser steps together
                            out[f"optim.{opt_name}.step"] = v.detach().clone() if torch.is_tensor(v) else torch.tensor(v)
                        else:
                            moments.setdefault(prefix, {}).setdefault(k, {})[name] = v
            for prefix, by_kind in moments.items():
                for k, values in by_kind.items():
                    joined = _join_inputs(modules[prefix], values) if prefix in modules else values
                    for name, v in joined.items():
                        out[f"optim.{opt_name}.{_key(prefix, name)}.{k}"] = v.detach().clone()
        out["updates"] = torch.tensor([self.updates], dtype=torch.int64)
        return out

    def load_state_tensors(self, tensors: Dict[str, torch.Tensor]) -> None:
        """Loads `state_tensors()` output, or a legacy state (saved before the layout-free
        format: moments by parameter index, first layers in the layout they trained in,
        which must then be this learner's)."""
        legacy = is_legacy_state(tensors)
        if not legacy and int(tensors["state_format"][0]) != STATE_FORMAT:
            raise ValueError(f"learner state format {int(tensors['state_format'][0])}; this version reads {STATE_FORMAT}")
        modules = self._modules()
        for prefix, module in modules.items():
            state = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
            module.load_state_dict(_part_inputs(module, state))  # a legacy state has nothing to part
        with torch.no_grad():
            self.log_alpha.copy_(tensors["log_alpha"][0])
        for opt_name, opt in self.optimizers.items():
            state = opt.state_dict()
            moments = _moments_by_index(tensors, opt_name) if legacy else self._moments_by_name(tensors, opt_name, opt)
            state["state"] = _shaped_like(moments, [p for group in opt.param_groups for p in group["params"]])
            opt.load_state_dict(state)
        self.updates = int(tensors["updates"][0])

    def _moments_by_name(self, tensors, opt_name: str, opt) -> Dict[int, Dict[str, torch.Tensor]]:
        """Adam's per-parameter state for `opt`, from the layout-free keys."""
        step = tensors.get(f"optim.{opt_name}.step")
        if step is None:  # never stepped
            return {}
        modules, owners = self._modules(), self._owners()
        by_network: Dict[str, Dict[str, Dict[str, torch.Tensor]]] = {}
        head = f"optim.{opt_name}."
        for key, v in tensors.items():
            if key.startswith(head) and key != head + "step":
                rest, k = key[len(head) :].rsplit(".", 1)
                prefix, _, name = rest.partition(".")
                by_network.setdefault(prefix, {}).setdefault(k, {})[name] = v
        parted = {prefix: {k: (_part_inputs(modules[prefix], vals) if prefix in modules else vals)
                           for k, vals in by_kind.items()} for prefix, by_kind in by_network.items()}
        per_param = {}
        for idx, param in enumerate(p for group in opt.param_groups for p in group["params"]):
            prefix, name = owners[id(param)]
            per_param[idx] = {"step": step.clone(), **{k: vals[name] for k, vals in parted[prefix].items()}}
        return per_param


def _shaped_like(per_param: Dict[int, Dict[str, torch.Tensor]], params) -> Dict[int, Dict[str, torch.Tensor]]:
    """Adam moments in their parameter's shape, and its step a scalar. Legacy states kept
    the temperature's moments and step as 1-element vectors (log alpha was one then);
    Adam's update cannot broadcast those onto the scalar log alpha."""
    shaped = {}
    for idx, moments in per_param.items():
        shape = params[idx].shape
        shaped[idx] = {k: (v.reshape(()) if k == "step" else v.reshape(shape)) for k, v in moments.items()}
    return shaped


def _moments_by_index(tensors, opt_name: str) -> Dict[int, Dict[str, torch.Tensor]]:
    """Adam's per-parameter state for optimiser `opt_name`, from a legacy state's keys."""
    prefix = f"optim.{opt_name}."
    per_param: Dict[int, Dict[str, torch.Tensor]] = {}
    for k, v in tensors.items():
        if k.startswith(prefix):
            idx, field_name = k[len(prefix) :].split(".", 1)
            per_param.setdefault(int(idx), {})[field_name] = v
    return per_param


STATE_FORMAT = 2  # 2: layout-free (first layers joined, moments by parameter name)


def is_legacy_state(tensors: Dict[str, torch.Tensor]) -> bool:
    return "state_format" not in tensors


def _key(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if name else prefix


def _input_layers(module: nn.Module):
    for name, sub in module.named_modules():
        if isinstance(sub, InputLayer) and sub.split is not None:
            yield (f"{name}." if name else ""), sub


def _join_inputs(module: nn.Module, state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """A dict keyed like `module`'s parameters (weights, or Adam moments) with each split
    first layer's two blocks replaced by its plain `weight`."""
    state = dict(state)
    for p, layer in _input_layers(module):
        if p + "dense_weight" in state:
            state[p + "weight"] = layer.join(state.pop(p + "dense_weight"), state.pop(p + "sparse_weight"))
    return state


def _part_inputs(module: nn.Module, state: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """The inverse of `_join_inputs`, for loading into `module`'s layout."""
    state = dict(state)
    for p, layer in _input_layers(module):
        if p + "weight" in state:
            state[p + "dense_weight"], state[p + "sparse_weight"] = (t.contiguous() for t in layer.part(state.pop(p + "weight")))
    return state

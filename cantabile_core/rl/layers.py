"""The learner's fast paths: the same mathematics as plain layers, computed faster.

- A first layer that applies the sparse look-ahead inputs as a sum of the weight columns
  of their non-zero entries (`InputLayer` with an `ObservationSplit`), instead of a dense
  matmul over mostly zeros.
- An ensemble of MLPs as one batched matmul (`EnsembleLinear`, `EnsembleLayerNorm`,
  assembled into `MLP`), so the twin critics cost one pass.
- `copy_weights` and `export_actor_state` move weights between the fast and the plain
  layouts; `tests/test_sac.py` checks that both compute the same function.
"""

import math
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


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
    """`members` independent GELU MLPs (`num_layers` hidden layers of `hidden_dim` units,
    LayerNorm before each GELU if asked) evaluated as one batched computation."""

    def __init__(self, obs_dim, extra_dim, out_dim, hidden_dim, num_layers, members, split, layer_norm):
        super().__init__()
        self.input = InputLayer(obs_dim, extra_dim, hidden_dim, members, split)
        self.hidden = nn.ModuleList(EnsembleLinear(hidden_dim, hidden_dim, members) for _ in range(num_layers - 1))
        self.norms = (nn.ModuleList(EnsembleLayerNorm(hidden_dim, members) for _ in range(num_layers))
                      if layer_norm else None)
        self.output = EnsembleLinear(hidden_dim, out_dim, members)

    def forward(self, obs, extra=None) -> torch.Tensor:
        x = self.input(obs, extra)
        for i, layer in enumerate([None, *self.hidden]):
            if layer is not None:
                x = layer(x)
            if self.norms is not None:
                x = self.norms[i](x)
            x = F.gelu(x)
        return self.output(x)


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


def export_actor_state(actor: nn.Module) -> Dict[str, torch.Tensor]:
    """The actor's state in the plain dense layout, whatever layout it trains in."""
    state = {k: v.detach().cpu().clone() for k, v in actor.state_dict().items() if not k.startswith("net.input.")}
    state["net.input.weight"] = actor.net.input.full_weight().cpu().clone()
    state["net.input.bias"] = actor.net.input.bias.detach().cpu().clone()
    return state


def _nets(module: nn.Module):
    """The MLPs inside an actor (`net`) or critics (`nets`)."""
    return list(module.nets) if hasattr(module, "nets") else [module.net]

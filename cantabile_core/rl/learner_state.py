"""The learner's resumable state as named tensors: networks, Adam moments, temperature.

The first layers (weights and their Adam moments) are stored in the plain
(members, in, out) layout whatever layout the learner trains in, so a state saved by the
eager (sparse) learner resumes in the compiled (dense) one and back. Moments are keyed by
parameter name, not position. A legacy state (saved before this format: moments by
parameter index, first layers in the layout they trained in) still loads.
"""

from typing import Dict, Tuple

import torch
from torch import nn

from cantabile_core.rl.layers import InputLayer


def state_tensors(learner) -> Dict[str, torch.Tensor]:
    """Every tensor needed to resume: networks, optimiser moments, temperature.

    The first layers (weights and their Adam moments) are stored in the plain
    (members, in, out) layout whatever layout this learner trains in, so a state saved
    by the eager (sparse) learner resumes in the compiled (dense) one and back.
    """
    out = {"state_format": torch.tensor([STATE_FORMAT])}
    for prefix, module in _networks(learner).items():
        for k, v in _join_inputs(module, module.state_dict()).items():
            out[f"{prefix}.{k}"] = v
    out["log_alpha"] = learner.log_alpha.detach().reshape(1)
    owners, modules = _owners(learner), _networks(learner)
    for opt_name, opt in learner.optimizers.items():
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
    out["updates"] = torch.tensor([learner.updates], dtype=torch.int64)
    return out

def load_state_tensors(learner, tensors: Dict[str, torch.Tensor]) -> None:
    """Loads `state_tensors()` output, or a legacy state (saved before the layout-free
    format: moments by parameter index, first layers in the layout they trained in,
    which must then be this learner's)."""
    legacy = is_legacy_state(tensors)
    if not legacy and int(tensors["state_format"][0]) != STATE_FORMAT:
        raise ValueError(f"learner state format {int(tensors['state_format'][0])}; this version reads {STATE_FORMAT}")
    modules = _networks(learner)
    for prefix, module in modules.items():
        state = {k[len(prefix) + 1 :]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
        module.load_state_dict(_part_inputs(module, state))  # a legacy state has nothing to part
    with torch.no_grad():
        learner.log_alpha.copy_(tensors["log_alpha"][0])
    for opt_name, opt in learner.optimizers.items():
        state = opt.state_dict()
        moments = _moments_by_index(tensors, opt_name) if legacy else _moments_by_name(learner, tensors, opt_name, opt)
        state["state"] = _shaped_like(moments, [p for group in opt.param_groups for p in group["params"]])
        opt.load_state_dict(state)
    learner.updates = int(tensors["updates"][0])

def _moments_by_name(learner, tensors, opt_name: str, opt) -> Dict[int, Dict[str, torch.Tensor]]:
    """Adam's per-parameter state for `opt`, from the layout-free keys."""
    step = tensors.get(f"optim.{opt_name}.step")
    if step is None:  # never stepped
        return {}
    modules, owners = _networks(learner), _owners(learner)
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


def _networks(learner) -> Dict[str, nn.Module]:
    return {"actor": learner.actor, "critic": learner.critic, "target_critic": learner.target_critic}


def _owners(learner) -> Dict[int, Tuple[str, str]]:
    """id(parameter) -> (network, parameter name)."""
    owners = {id(p): (prefix, name) for prefix, m in _networks(learner).items() for name, p in m.named_parameters()}
    owners[id(learner.log_alpha)] = ("log_alpha", "")
    return owners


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

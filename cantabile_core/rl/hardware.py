"""What this machine can do, and the settings a run takes from it: bf16, torch.compile, threads, device."""

import os
import shutil
from typing import Dict

import torch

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


def arithmetic_kind() -> Dict[str, object]:
    """What decides a trained policy's rollout to the last bit on this CPU: its model and the
    kernels torch dispatches to on it (AVX2, AVX512, ...). MuJoCo and NumPy roll out alike on
    any x86 CPU seen here; torch's float32 matmuls round differently between kernels, and
    the contact dynamics amplify the last bit into other notes."""
    return {"cpu_model": cpu_info()["model"], "torch_kernels": torch.backends.cpu.get_cpu_capability()}


def native_bf16(device: torch.device, cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether bf16 matmuls run natively on `device`: a CUDA device that supports them, or
    a CPU with AMX or AVX512-BF16. Elsewhere autocast emulates bf16 and costs more than
    fp32: 198 against 95 ms per update on a Skylake Xeon without either."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return any(flag in cpu_info(cpuinfo)["flags"] for flag in BF16_CPU_FLAGS)


COMPILE_MIN_STEPS = 20_000  # below this, compiling (about 30 s a process) does not pay back


def use_bf16(config, device: torch.device) -> bool:
    if config.bf16 != "auto":
        return config.bf16 == "on"
    return native_bf16(device)


def core_share(runs: int = 1, reserved: int = 0) -> int:
    """Learner threads for each of `runs` runs sharing this machine's cores, less
    `reserved` cores kept for other work (at least one thread each)."""
    return max(1, ((os.cpu_count() or 1) - reserved) // max(runs, 1))


def learner_threads(config) -> int:
    """The learner's torch threads: `config.threads`, or else OMP_NUM_THREADS where the
    environment sets it (as torch itself reads it), or else every core. The simulation
    workers take little of theirs (3 ms a step against a learner's 30-90 ms update), and
    alone on the machine an update on two threads measured 52 against 87 ms on one
    (Skylake, fp32). Beside other busy processes, threads that wait on each other cost far
    more than they gain: a 176-step run on two threads, while two rehearsals held both
    cores, took 66 s of training against 23 s on one (AMD EPYC)."""
    if config.threads:
        return config.threads
    omp = os.environ.get("OMP_NUM_THREADS", "")
    return int(omp) if omp.isdigit() and int(omp) > 0 else core_share()


def use_compile(config, device: torch.device) -> bool:
    if config.compile != "auto":
        return config.compile == "on"
    has_compiler = any(shutil.which(cc) for cc in ("g++", "c++", "clang++"))
    return device.type == "cpu" and has_compiler and config.steps >= COMPILE_MIN_STEPS


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)

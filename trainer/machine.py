"""What machine this is, as far as float results depend on it.

Two CPUs give bit-identical torch results only when they run the same kernels: the same torch build
and the same instruction-set path (oneDNN/MKL pick AVX2, AVX-512 or AMX code at run time, and the
reduction order differs between them). Bags record `machine_info()` so that replay can tell
"exact" from "equal to float rounding" (docs/replay.md), and every benchmark prints it in its header.
"""
from __future__ import annotations

import platform
from pathlib import Path

import torch

# The CPU flags that change which matmul / elementwise kernels torch runs (Linux /proc/cpuinfo names).
KERNEL_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile")


def _cpuinfo() -> tuple[str, set[str]]:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            model = value.strip()
        elif key.strip() == "flags":
            flags = set(value.split())
            break  # every core lists the same flags
    return model, flags


def machine_info(threads: int | None = None) -> dict:
    """CPU model, the kernel-relevant ISA flags, torch's chosen CPU path, torch version and threads."""
    from trainer.precision import bf16_supported

    model, flags = _cpuinfo()
    return {"cpu_model": model, "isa": sorted(f for f in KERNEL_FLAGS if f in flags),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "bf16_kernels": bf16_supported("cpu"),
            "torch": torch.__version__, "threads": int(threads if threads is not None else torch.get_num_threads()),
            "platform": platform.platform()}


def gpu_info(device: str | torch.device) -> dict | None:
    """The GPU a CUDA benchmark ran on: model, memory, compute capability, driver, and torch's CUDA and cuDNN
    builds; None for the CPU."""
    device = torch.device(device)
    if device.type != "cuda":
        return None
    props = torch.cuda.get_device_properties(device)
    return {"gpu_model": props.name, "memory_gib": round(props.total_memory / 2 ** 30, 1),
            "compute_capability": f"{props.major}.{props.minor}", "driver": _nvidia_driver(),
            "cuda": torch.version.cuda, "cudnn": torch.backends.cudnn.version(), "torch": torch.__version__}


def _nvidia_driver() -> str | None:
    import subprocess

    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None


def describe_gpu(info: dict | None) -> str:
    if not info:
        return "cpu"
    return (f"{info['gpu_model']} ({info['memory_gib']} GiB, compute {info['compute_capability']}; driver "
            f"{info.get('driver') or '?'}; CUDA {info.get('cuda')}, cuDNN {info.get('cudnn')}, torch {info['torch']})")


def same_kernels(a: dict | None, b: dict | None) -> bool:
    """True when two `machine_info` records run the same kernels, so the same inputs give the same bits.
    A missing record (a bag from before machines were recorded) is never the same."""
    if not a or not b:
        return False
    keys = ("isa", "cpu_capability", "bf16_kernels", "torch", "threads")
    return all(a.get(k) == b.get(k) for k in keys)


def describe(info: dict | None) -> str:
    """One line for a table header or a report: 'AMD EPYC (avx2 fma; torch kernels AVX2; ...; 1 thread)'."""
    if not info:
        return "a machine the record does not name"
    threads = info.get("threads")
    isa = " ".join(info.get("isa") or []) or "no AVX2"
    return (f"{info.get('cpu_model', '?')} ({isa}; torch kernels {info.get('cpu_capability', '?')}; bf16 kernels "
            f"{'yes' if info.get('bf16_kernels') else 'no'}; torch {info.get('torch', '?')}, "
            f"{threads} thread{'s' if threads != 1 else ''})")

"""What every benchmark prints first: the machine it ran on; and how the A/Bs print their arms."""

from __future__ import annotations

import os
import platform
import statistics

import torch

from c3f._machine import cpuinfo_field


def cpu_name() -> str:
    """The CPU model, from /proc/cpuinfo where there is one."""
    return cpuinfo_field("model name") or platform.processor() or "unknown CPU"


def machine_description() -> str:
    """One line: CPU, cores, torch threads, load, torch and Python versions (and the GPU if any)."""
    load = f", load average {os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else ""
    gpu = f", GPU {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ""
    return (
        f"machine: {cpu_name()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads{load}{gpu}; "
        f"torch {torch.__version__}, python {platform.python_version()}"
    )


def print_ms_per_update(times: dict[str, list[float]]) -> None:
    """One line per arm of an interleaved A/B: the median, min and max over rounds, in ms (``times``:
    seconds per update in each round, by arm)."""
    for name, t in times.items():
        print(
            f"{name:>12}  median {statistics.median(t) * 1e3:7.1f}  min {min(t) * 1e3:7.1f}  max {max(t) * 1e3:7.1f}"
        )

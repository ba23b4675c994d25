"""What this machine's CPU says of itself (for benchmark headers and build caches)."""

from __future__ import annotations


def cpuinfo_field(name: str, path: str = "/proc/cpuinfo") -> str | None:
    """The value of the first ``name`` line of ``path`` (Linux's ``/proc/cpuinfo``; e.g.
    ``"model name"``, ``"flags"``), or None where there is no such file or line."""
    try:
        with open(path) as info:
            for line in info:
                key, sep, value = line.partition(":")
                if sep and key.strip() == name:
                    return value.strip()
    except OSError:
        pass
    return None

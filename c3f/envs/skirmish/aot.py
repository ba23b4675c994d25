"""The skirmish step built ahead of time: ``SkirmishCore(compile="aot")``.

At a few battles a step is overhead, not arithmetic: on a 2-core Xeon the ``torch.compile`` step at
B = 1 spends about half its time in the Python around its generated code (dynamo's frame entry and
guards, AOTAutograd's runtime wrapper, the write-back of the state). Here the same step
(:meth:`SkirmishCore._advance` after the action check) is exported as a function of the actions
and every tensor the core holds (``torch.export``, non-strict), built into a C++ library by
AOTInductor with the compiled core's inductor options, and called through the library's flat
entry: about 1.9x the steps per second of ``compile=True`` at B = 1 there
(``benchmarks/ab_skirmish_aoti.py``; docs/skirmish.md has the measurements).

A build takes minutes, so packages are kept on disk (:func:`cache_dir`), named by everything a
build bakes in: the sources of this package, the core's class, the torch version, the CPU it was
built for (architecture, vector instruction set, the CPU's feature flags: inductor builds with
``-march=native``), the number of threads of its parallel loops, the inductor options, the unit
stats, the scenario (its Python numbers become constants of the graph), the slot counts, the batch
size and the device. A build holds a lock on a file beside the package (``flock(2)``), so
processes that miss the same package wait for one build instead of each building it; it is written
to a temporary file and renamed, so no process loads half a file (where ``flock`` is missing or
refused, that is the only guard).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import logging
import os
import platform
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch._inductor.cpu_vec_isa import pick_vec_isa
from torch._inductor.utils import parallel_num_threads

from c3f._machine import cpuinfo_field
from c3f.envs.skirmish.units import UNIT_TYPES

if TYPE_CHECKING:
    from c3f.envs.skirmish.core import SkirmishCore

__all__ = ["AOTStep", "cache_dir", "package_path"]

_LOG = logging.getLogger(__name__)
#: What the step returns, in the order of the library's first outputs.
OUTPUTS = ("reward", "terminated", "truncated", "won")


def cache_dir() -> Path:
    """Where the built steps are kept: ``$C3F_CACHE_DIR/skirmish_aot`` (default ``~/.cache/c3f``)."""
    root = os.environ.get("C3F_CACHE_DIR") or Path.home() / ".cache" / "c3f"
    return Path(root) / "skirmish_aot"


def state_names(core: SkirmishCore) -> list[str]:
    """Every tensor ``core`` holds (battle state, the layouts it writes, its constants): the
    library's inputs after the actions, and its outputs after :data:`OUTPUTS`."""
    return [k for k, v in vars(core).items() if isinstance(v, torch.Tensor)]


def _cpu_flags() -> str:
    """The CPU's feature flags (Linux), else the processor's name: ``-march=native`` code for one
    CPU may use instructions another CPU of the same vector ISA lacks."""
    return cpuinfo_field("flags") or platform.processor()


def package_path(core: SkirmishCore, options: dict, folder: Path | None = None) -> Path:
    """The package of ``core``'s step built with inductor ``options`` (in ``folder``, default
    :func:`cache_dir`): its name digests everything the build depends on."""
    here = Path(__file__).parent
    digest = hashlib.sha256()
    for source in sorted(here.glob("*.py")):
        digest.update(source.name.encode() + source.read_bytes())
    tensors = [(k, tuple(getattr(core, k).shape), str(getattr(core, k).dtype)) for k in state_names(core)]
    key = (
        # the step traced is the class's (a subclass may override its rules)
        f"{type(core).__module__}.{type(core).__qualname__}",
        torch.__version__,
        # inductor builds for this CPU (-march=native): a cache shared by other machines must not
        # hand them this library
        platform.machine(),
        str(pick_vec_isa()),
        _cpu_flags(),
        parallel_num_threads(),  # the generated parallel loops are built for this many threads
        repr(UNIT_TYPES),  # the unit stats become constants of the graph (the core's _col)
        sorted(options.items()),
        repr(core.scenario),
        core.batch_size,
        core.n_allies,
        core.n_enemies,
        str(core.device),
        tensors,
    )
    digest.update(repr(key).encode())
    name = f"{core.scenario.name}_b{core.batch_size}_n{core.n_allies}_m{core.n_enemies}_{digest.hexdigest()[:16]}.pt2"
    return (cache_dir() if folder is None else folder) / name


_GONE = object()  # what a Python attribute the step deleted reads as


class _FunctionalStep(torch.nn.Module):
    """``SkirmishCore._advance`` as a function of the actions and the core's tensors, for export."""

    def __init__(self, core: SkirmishCore) -> None:
        super().__init__()
        self.shell = copy.copy(core)
        self.shell._skip_idle_ticks = False  # the eager shortcut branches on data; a graph cannot
        self.names = state_names(core)

    def forward(self, actions: torch.Tensor, *state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        for k, v in zip(self.names, state, strict=True):
            setattr(self.shell, k, v)
        python = {k: v for k, v in vars(self.shell).items() if not isinstance(v, torch.Tensor)}
        out = type(self.shell)._advance(self.shell, actions)
        # Only the tensors in self.names are written back after a call: a step that made a new
        # tensor attribute, or changed a Python one (a number would be baked in), would be lost.
        after = vars(self.shell)
        added = sorted(set(state_names(self.shell)) ^ set(self.names))
        if added:
            raise RuntimeError(
                f"the step changed the core's tensor attributes ({added}); "
                "expected the same tensors before and after: the built step could not write them back"
            )
        changed = sorted(k for k, v in python.items() if after.get(k, _GONE) is not v)
        if changed:
            raise RuntimeError(
                f"the step changed the core's Python attributes {changed}; "
                "expected only tensors to change (a built step bakes Python values in as constants)"
            )
        return tuple(out[k] for k in OUTPUTS) + tuple(getattr(self.shell, k) for k in self.names)


def _partial_prefix(path: Path) -> str:
    """The name a build in progress of ``path`` starts with (a killed build leaves such a file)."""
    return f".{path.stem}.partial-"


def _build(core: SkirmishCore, options: dict, path: Path) -> None:
    _LOG.warning(
        "building the skirmish step ahead of time (minutes, once per setting and batch size): %s", path
    )
    actions = torch.ones(core.batch_size, core.n_allies, dtype=torch.long, device=core.device)
    state = tuple(getattr(core, k) for k in state_names(core))
    program = torch.export.export(_FunctionalStep(core), (actions, *state), strict=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_partial_prefix(path), suffix=".pt2", dir=path.parent)
    os.close(fd)
    try:
        with warnings.catch_warnings():
            # torch 2.13's own deep copy of the exported graph trips its pytree deprecation
            warnings.filterwarnings(
                "ignore", r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning
            )
            # a copy: the build adds its own entries to the dict (the next package's name reads it)
            torch._inductor.aoti_compile_and_package(
                program, package_path=tmp, inductor_configs=dict(options)
            )
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would shut out the other users of a shared cache
        os.replace(tmp, path)  # atomic: another process loads the whole package or builds its own
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def _build_lock(path: Path) -> Iterator[bool]:
    """Holds an exclusive lock on ``<path>.lock`` (released when the process ends, if not before);
    yields whether the lock is held (False where ``flock`` is missing or refused)."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): concurrent misses each build; the rename still guards
        yield False
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_name(path.name + ".lock")
    # Read-only: flock needs no write access, so the other users of a shared cache can take the
    # lock on a file this one created.
    fd = os.open(lock, os.O_RDONLY | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held = True
        except BlockingIOError:
            _LOG.warning("waiting for another process's build of %s (it holds %s)", path, lock)
            fcntl.flock(fd, fcntl.LOCK_EX)
            held = True
        except OSError as error:  # a filesystem without flock (some NFS, FUSE mounts)
            _LOG.warning("cannot lock %s (%s): building without the lock", lock, error)
            held = False
        try:
            yield held
        finally:
            if held:
                fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _ensure_built(core: SkirmishCore, options: dict, path: Path) -> None:
    """Builds ``core``'s step into ``path`` unless it is there; one process builds at a time, and
    a process that waited for another's build of the same package uses it."""
    if path.exists():
        return
    with _build_lock(path) as held:
        if path.exists():  # built by the process that held the lock before
            return
        if held:  # nobody else is building this package: what is left of one was killed
            for partial in path.parent.glob(_partial_prefix(path) + "*"):
                partial.unlink(missing_ok=True)
        _build(core, options, path)


class AOTStep:
    """``core``'s step as a built library: called with the actions ``[B, N]``, it advances ``core``
    (its tensors are replaced by the library's outputs) and returns :meth:`SkirmishCore.step`'s dict.

    Args:
        core: the core whose step it is; its shapes, scenario and device are the build's.
        options: inductor options of the build.
        folder: where packages are kept (default :func:`cache_dir`).
    """

    def __init__(self, core: SkirmishCore, options: dict, folder: Path | None = None) -> None:
        self.core = core
        self.names = state_names(core)
        self.path = package_path(core, options, folder)
        _ensure_built(core, options, self.path)
        try:
            package = torch._inductor.aoti_load_package(str(self.path))
        except Exception as error:  # a damaged file, or one a torch of another build cannot read
            raise RuntimeError(
                f"cannot load the built skirmish step {self.path} ({error}); delete it to build it again"
            ) from error
        # The loader's entry takes and returns flat lists; the package's Python wrapper parses its
        # call spec and flattens the inputs on every call (100-350 us a step at B = 1 here).
        loader = getattr(package, "loader", None)
        self._run: Callable[[list[torch.Tensor]], list[torch.Tensor]] = (
            loader.run if callable(getattr(loader, "run", None)) else lambda flat: package(*flat)
        )

    def __call__(self, actions: torch.Tensor) -> dict[str, torch.Tensor]:
        core = self.core
        # The library reads its inputs with the strides it was built for and checks none of them:
        # strided actions (a column of a stored rollout) would be misread, an expanded one read
        # out of bounds. The core's own tensors keep their layout (the step writes them back).
        flat = [actions.contiguous(), *(getattr(core, k) for k in self.names)]
        out = self._run(flat)
        for k, v in zip(self.names, out[len(OUTPUTS) :], strict=True):
            setattr(core, k, v)
        return dict(zip(OUTPUTS, out[: len(OUTPUTS)], strict=True))

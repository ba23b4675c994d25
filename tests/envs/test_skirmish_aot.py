"""``SkirmishCore(compile="aot")``: the whole step built ahead of time (``c3f.envs.skirmish.aot``).

The build takes minutes, so the tests that build are ``slow`` and share one package (one
scenario and batch size) in a temporary cache folder; the default run checks the refusals and what
names a package, which need no build.
"""

import threading
import time
from dataclasses import replace

import pytest
import torch

from c3f.envs.skirmish import SkirmishEnv
from c3f.envs.skirmish import aot as aot_module
from c3f.envs.skirmish.aot import package_path
from c3f.envs.skirmish.core import _AOT_STEP_OPTIONS, SkirmishCore
from c3f.envs.skirmish.policies import attack_nearest, random_actions
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.envs.skirmish.units import UNIT_TYPES

SCENARIO = SkirmishScenario.from_name("3s2z_vs_3s2z")
BATCH = 2


def test_compile_aot_refusals_name_the_argument():
    with pytest.raises(ValueError, match=r"compile='jit'; expected a bool or 'aot'"):
        SkirmishCore(SCENARIO, compile="jit")
    with pytest.raises(ValueError, match=r"compile='aot' with batch_size=257; expected at most 256"):
        SkirmishCore(SCENARIO, batch_size=257, compile="aot")
    with pytest.raises(ValueError, match=r"compile='aot' with device=meta; expected a CPU device"):
        SkirmishCore(SCENARIO, device="meta", compile="aot")
    with pytest.raises(ValueError, match=r"compile_core='jit'; expected a bool or 'aot'"):
        SkirmishEnv(SCENARIO, compile_core="jit")


class _SubclassedCore(SkirmishCore):
    """Another class traces its own step (its overrides), so it is another package."""


def test_a_package_is_named_by_what_its_build_bakes_in(monkeypatch, tmp_path):
    def path(
        scenario=SCENARIO, batch_size=BATCH, seed=0, options=_AOT_STEP_OPTIONS, kind=SkirmishCore, **kwargs
    ):
        core = kind(scenario, batch_size=batch_size, seed=seed, **kwargs)
        return package_path(core, options, tmp_path)

    def path_with(name, value):  # the name under another value of what the build reads around it
        with monkeypatch.context() as patch:
            patch.setattr(aot_module, name, lambda: value)
            return path()

    def path_with_stalker(**stats):
        with monkeypatch.context() as patch:
            patch.setitem(UNIT_TYPES, "stalker", replace(UNIT_TYPES["stalker"], **stats))
            return path()

    base = path()
    assert base.parent == tmp_path and base.suffix == ".pt2"
    assert path(seed=5) == base  # the battles' state is an input, not part of the build
    others = [
        path(scenario=SkirmishScenario.from_name("2s3z_vs_2s3z")),  # same team size, other units
        path(scenario=replace(SCENARIO, reward_win=100.0)),  # same name, a number the graph bakes in
        path(scenario=replace(SCENARIO, episode_limit=60)),
        path(batch_size=BATCH + 1),
        path(max_allies=6),
        path(max_enemies=6),
        path(options={**_AOT_STEP_OPTIONS, "memory_planning": False}),
        path(scenario=replace(SCENARIO, substeps=4)),
        path(kind=_SubclassedCore),
        # the same prefix (setting, batch, slots): only the digest can tell these apart
        path_with_stalker(damage=UNIT_TYPES["stalker"].damage + 1),
        path_with("_cpu_flags", "fpu sse2 avx2"),
        path_with("parallel_num_threads", 7),
    ]
    assert len({base, *others}) == 1 + len(others)
    assert path() == base  # the patches are gone: the name is a function of what it reads


class _CoreThatAddsATensor(SkirmishCore):
    def _advance(self, actions):
        out = super()._advance(actions)
        self.extra = torch.zeros(1)  # not among the tensors a built step writes back
        return out


class _CoreThatReplacesAPythonValue(SkirmishCore):
    def _advance(self, actions):
        out = super()._advance(actions)
        self.scenario = replace(self.scenario)  # a build would bake the first one in
        return out


class _CoreThatDeletesAPythonValue(SkirmishCore):
    def _advance(self, actions):
        out = super()._advance(actions)
        del self._generators  # the core after a built step would still have them
        return out


def test_a_step_that_a_build_could_not_write_back_is_refused_before_building():
    def trace(kind):  # the exported function, run eagerly (what export traces, without a build)
        core = kind(SCENARIO, batch_size=BATCH, seed=1)
        state = [getattr(core, k) for k in aot_module.state_names(core)]
        return aot_module._FunctionalStep(core)(torch.ones(BATCH, core.n_allies, dtype=torch.long), *state)

    assert len(trace(SkirmishCore)) == len(aot_module.OUTPUTS) + len(
        aot_module.state_names(SkirmishCore(SCENARIO))
    )
    with pytest.raises(RuntimeError, match=r"changed the core's tensor attributes \(\['extra'\]\)"):
        trace(_CoreThatAddsATensor)
    with pytest.raises(RuntimeError, match=r"changed the core's Python attributes \['scenario'\]"):
        trace(_CoreThatReplacesAPythonValue)
    with pytest.raises(RuntimeError, match=r"changed the core's Python attributes \['_generators'\]"):
        trace(_CoreThatDeletesAPythonValue)


def test_the_default_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("C3F_CACHE_DIR", str(tmp_path))
    assert aot_module.cache_dir() == tmp_path / "skirmish_aot"


def test_builders_that_miss_one_package_at_once_build_it_once(monkeypatch, tmp_path):
    # flock locks an open file, so two threads that open the lock file each contend as two
    # processes would; a barrier lines them up at the check, and the build only logs and waits.
    package, builds, errors = tmp_path / "step.pt2", [], []
    at_the_check = threading.Barrier(2, timeout=30)

    def build(core, options, path):
        builds.append(threading.current_thread().name)
        time.sleep(0.5)
        path.write_bytes(b"built")

    monkeypatch.setattr(aot_module, "_build", build)

    def miss():
        try:
            at_the_check.wait()
            aot_module._ensure_built(None, {}, package)
            assert package.exists()  # each comes back with a package to load, the waiter too
        except BaseException as error:  # a thread's exception would be printed, not raised
            errors.append(error)

    racers = [threading.Thread(target=miss, name=name, daemon=True) for name in "ab"]
    for racer in racers:
        racer.start()
    for racer in racers:
        racer.join(timeout=60)
    assert not errors and not any(racer.is_alive() for racer in racers)
    assert package.read_bytes() == b"built" and len(builds) == 1


def test_a_build_clears_what_a_killed_build_of_its_package_left(monkeypatch, tmp_path):
    package = tmp_path / "step.pt2"
    left = [tmp_path / ".step.partial-abc123.pt2", tmp_path / ".other.partial-abc123.pt2"]
    for file in left:
        file.write_bytes(b"half a build")
    monkeypatch.setattr(aot_module, "_build", lambda core, options, path: path.write_bytes(b"built"))
    aot_module._ensure_built(None, {}, package)
    assert package.read_bytes() == b"built"
    assert not left[0].exists() and left[1].exists()  # another package's is not this build's to clear


@pytest.fixture(scope="module")
def aot_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("C3F_CACHE_DIR", str(tmp_path_factory.mktemp("c3f_cache")))
        yield aot_module.cache_dir()


@pytest.fixture(scope="module")
def built(aot_cache):
    """The one build of these tests (about 3 min): the package of SCENARIO at BATCH battles."""
    options = dict(_AOT_STEP_OPTIONS)
    core = SkirmishCore(SCENARIO, batch_size=BATCH, seed=4, compile="aot")
    assert options == _AOT_STEP_OPTIONS  # the build did not add to them (the next name reads them)
    assert core._advance.path.parent == aot_cache and core._advance.path.exists()
    return core._advance.path


@pytest.mark.slow
def test_the_aot_step_plays_the_compiled_steps_battles(built):
    """Step by step, with the action check, partial resets and strided actions, every tensor of the
    core equals the ``torch.compile`` core's (the same generated arithmetic)."""
    ahead = SkirmishCore(SCENARIO, batch_size=BATCH, seed=4, compile="aot")
    compiled = SkirmishCore(SCENARIO, batch_size=BATCH, seed=4, compile=True)
    g = torch.Generator().manual_seed(0)
    partial_resets = 0
    for t in range(150):
        actions = (
            attack_nearest(ahead) if bool(torch.rand((), generator=g) < 0.5) else random_actions(ahead, g)
        )
        if t % 2:  # a strided view, as a column of a stored rollout is: the library must not misread it
            actions = torch.stack([actions, torch.zeros_like(actions)], -1)[..., 0]
            assert not actions.is_contiguous()
        out_a, out_c = ahead.step(actions), compiled.step(actions)
        for key in out_c:
            assert torch.equal(out_a[key], out_c[key]), key
        for name, value in vars(compiled).items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(getattr(ahead, name), value), name
        if ahead.done.any():
            done = ahead.done.clone()
            partial_resets += int(not done.all())
            ahead.reset(done)
            compiled.reset(done)
    assert partial_resets >= 1
    bad = torch.full((BATCH, ahead.n_allies), 6 + ahead.n_enemies + 3)  # out of range: still checked
    with pytest.raises(ValueError, match="actions"):
        ahead.step(bad)


@pytest.mark.slow
def test_a_built_step_is_loaded_not_rebuilt_and_serves_the_torchrl_env(built, monkeypatch):
    def no_build(*args, **kwargs):
        raise AssertionError("built again")

    monkeypatch.setattr(aot_module, "_build", no_build)
    again = SkirmishCore(SCENARIO, batch_size=BATCH, seed=1, compile="aot")  # another seed: the same build
    assert again._advance.path == built
    env_aot = SkirmishEnv(SCENARIO, batch_size=[BATCH], seed=3, compile_core="aot")
    env_compiled = SkirmishEnv(SCENARIO, batch_size=[BATCH], seed=3, compile_core=True)
    torch.manual_seed(0)
    a = env_aot.rollout(40, break_when_any_done=False)
    torch.manual_seed(0)
    c = env_compiled.rollout(40, break_when_any_done=False)
    assert (a == c).all()

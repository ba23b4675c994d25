"""Generated bad values for every config field, ``MetaLearner`` argument and recipe flag: each must
be refused with a ``ValueError`` / ``TypeError`` (the recipe: exit 2 and a message) naming it."""

from __future__ import annotations

import dataclasses
import math

import pytest
from bad_input_rules import expect_error_naming
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from recipe_modules import load_recipe

from c3f.algorithms import ALGORITHMS, make_algorithm
from c3f.envs import make_task, task_sequence
from c3f.meta import MetaLearner, MetaRates, TrainerConfig

#: values no int / float / bool / choice field accepts (a bool is no count, NaN and inf no rate)
NEVER_VALID = st.sampled_from([None, "3", [1], math.nan, math.inf, -math.inf, object()])
NEGATIVE = st.one_of(st.integers(-(10**6), -1), st.floats(-1e6, -1e-3))


def _bad_for(field: dataclasses.Field, default, signed: bool = False) -> st.SearchStrategy:
    """Values that ``field`` (its type from its default) can never take; ``signed``: a real that
    may be negative."""
    if isinstance(default, bool):
        return st.one_of(st.sampled_from([0, 1, "yes", None, 1.0]))
    if isinstance(default, int):
        return st.one_of(NEVER_VALID, NEGATIVE, st.just(True), st.floats(0.1, 0.9))
    if isinstance(default, float):
        return st.one_of(NEVER_VALID, st.just(True), *([] if signed else [st.floats(-1e6, -1e-3)]))
    if isinstance(default, str):
        return st.one_of(st.sampled_from(["", "nonsense", 3]))  # (None may mean "the default")
    return st.nothing()


def _fields(config_class):
    out = []
    instance = config_class()
    for field in dataclasses.fields(config_class):
        default = getattr(instance, field.name)
        if isinstance(default, bool | int | float | str) and default is not None:
            out.append((config_class.__name__, field.name))
    return out


CONFIGS = {cls.config_class.__name__: cls.config_class for cls in ALGORITHMS.values()}
CONFIGS["TrainerConfig"] = TrainerConfig
# Fields where a negative number is meaningful (a location, a lower bound that may be any real).
SIGNED = {("TrainerConfig", "reward_loc")}
FIELDS = sorted({f for cls in CONFIGS.values() for f in _fields(cls)} - SIGNED)


@pytest.mark.parametrize("config_name, field", FIELDS)
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_config_field_refuses_generated_bad_values(config_name, field, data):
    config_class = CONFIGS[config_name]
    default = getattr(config_class(), field)
    value = data.draw(_bad_for(next(f for f in dataclasses.fields(config_class) if f.name == field), default))
    expect_error_naming(field, lambda: config_class(**{field: value}))


def _sequence():
    return task_sequence("matrix", "climbing")


LEARNER_ARGS = {
    "meta_train_episodes": st.one_of(NEVER_VALID, NEGATIVE, st.just(0), st.just(True)),
    "meta_test_episodes": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "meta_updates": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "support_batch_episodes": st.one_of(st.sampled_from(["3", 1.5, math.nan]), NEGATIVE, st.just(0)),
    "query_batch_episodes": st.one_of(st.sampled_from(["3", 1.5, math.nan]), NEGATIVE, st.just(0)),
    "inner_steps": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "max_grad_norm": st.one_of(st.sampled_from(["3", math.nan, math.inf, 0.0]), NEGATIVE),
    "eval_every": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "eval_episodes": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "seed": st.one_of(NEVER_VALID, NEGATIVE, st.floats(0.1, 5.5)),
    "checkpoint_every": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "workers": st.one_of(NEVER_VALID, NEGATIVE, st.just(0)),
    "progress": st.sampled_from(["yes", 1, 0.0]),
    "wandb": st.sampled_from(["yes", 1, None]),
    "mode": st.sampled_from(["", "MAML!", "ppo", 3, None]),
    "rates": st.sampled_from([None, 0.1, {"alpha": 0.1}]),
    "trainer": st.sampled_from([{}, "fast", 3]),
    "algorithm": st.sampled_from([None, "dcg", 3]),
}


@pytest.mark.parametrize("argument", sorted(LEARNER_ARGS))
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_meta_learner_refuses_generated_bad_arguments(argument, data):
    kwargs = {
        "algorithm": make_algorithm("dcg", hidden_size=4),
        "rates": MetaRates(alpha=0.1, beta=0.05),
        "meta_train_episodes": 4,
        "meta_test_episodes": 2,
    }
    kwargs[argument] = data.draw(LEARNER_ARGS[argument])
    algorithm = kwargs.pop("algorithm")
    expect_error_naming(argument, lambda: MetaLearner(_sequence(), algorithm, **kwargs))


RECIPE = load_recipe("c3f_navigation")
RECIPE_FLAGS = {
    "--jobs": st.one_of(st.integers(-5, 0), st.sampled_from(["x", "1.5", ""])),
    "--threads": st.one_of(st.integers(-5, 0), st.sampled_from(["x", "1.5"])),
    "--seeds": st.sampled_from(["a", "-1", "0,-2", "", ",", "1.5"]),
    "--sequences": st.sampled_from(["0", "5", "x", "", "1,9"]),
    "--methods": st.sampled_from(["PPO", "C3F,x", "", "c3f"]),
    "--meta-train-episodes": st.one_of(st.integers(-5, 0), st.integers(1, 9), st.sampled_from(["x", "2.5"])),
    "--meta-test-episodes": st.one_of(st.integers(-5, 0), st.integers(11, 19), st.sampled_from(["x"])),
    "--eval-every": st.one_of(st.integers(-5, 0), st.integers(11, 19)),
    "--fine-tune-eps-start": st.one_of(
        st.floats(1.01, 100), st.floats(-100, -0.01), st.sampled_from(["x", "nan"])
    ),
    "--meta-batch-episodes": st.one_of(st.integers(16, 100), st.integers(-3, 0)),
}


@pytest.mark.parametrize("flag", sorted(RECIPE_FLAGS))
@settings(
    max_examples=5,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_recipe_refuses_generated_bad_flags_naming_them(flag, data, capsys):
    value = str(data.draw(RECIPE_FLAGS[flag]))
    with pytest.raises(SystemExit) as info:
        RECIPE.parse_config([f"{flag}={value}"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert flag in err, err


ENV_CONFIGS = {
    "navigation": make_task("navigation", "2x2").config,
    "skirmish": make_task("skirmish", "2s3z_vs_2s3z").config,
}
ENV_FIELDS = sorted(
    (family, field.name)
    for family, config in ENV_CONFIGS.items()
    for field in dataclasses.fields(config)
    if isinstance(getattr(config, field.name), bool | int | float | str)
)


#: Rewards that may be negative (a defeat bonus, a base).
ENV_SIGNED = {("navigation", "reward_base"), ("skirmish", "reward_defeat"), ("skirmish", "reward_win")}


@pytest.mark.parametrize("family, field", ENV_FIELDS)
@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_env_config_field_refuses_generated_bad_values(family, field, data):
    config = ENV_CONFIGS[family]
    value = data.draw(_bad_for(None, getattr(config, field), signed=(family, field) in ENV_SIGNED))
    expect_error_naming(field, lambda: dataclasses.replace(config, **{field: value}))

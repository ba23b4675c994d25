"""The C3F meta-update: MAML meta-gradients against finite differences, per-module rates, Reptile."""

import dataclasses
import math
import re

import pytest
import torch
from tensordict import TensorDict

from c3f.algorithms import DCG, QMIX, QMIXConfig
from c3f.envs import make_task
from c3f.meta import (
    MetaMode,
    MetaRates,
    MetaTask,
    distance_by_group,
    maml_meta_gradient,
    meta_step,
    meta_update,
    parameter_group_map,
    reptile_update,
)
from c3f.modules import CoordinationGraph, DCGValueNetwork
from c3f.objectives import DCGLoss
from c3f.testing import fake_dcg_batch

# The tiny float64 network of the finite-difference checks; F obs, A actions, N agents, S state.
N, A, F, S = 2, 2, 2, 3


def _batch(b=2, t=3, dtype=torch.float64):
    """A fake [B, T] replay batch as DCGLoss reads it."""
    return fake_dcg_batch(b, t, n_agents=N, n_actions=A, observation_size=F, state_size=S, dtype=dtype)


def _loss(gamma=0.0, hidden_size=3, state_size=None, n=N, a=A, f=F):
    net = DCGValueNetwork(f, a, CoordinationGraph.full(n), hidden_size=hidden_size, state_size=state_size)
    loss = DCGLoss(net, delay_value=False).double()
    loss.make_value_estimator(gamma=gamma)
    return loss


def _tasks(k=2, **kwargs):
    return [MetaTask(_batch(**kwargs), _batch(**kwargs)) for _ in range(k)]


def _plain(params):
    """Detached float64 copies of the parameters as a plain TensorDict."""
    return TensorDict({k: v.detach().clone() for k, v in params.items(True, True)}, [])


def _inner(loss, params, task, alpha, steps):
    """theta - alpha * grad L_support(theta), `steps` times, with a first-order autograd gradient only."""
    keys = list(params.keys(True, True))
    for _ in range(steps):
        leaves = [params.get(k).detach().requires_grad_(True) for k in keys]
        value = loss.functional_loss(
            task.support, TensorDict(dict(zip(keys, leaves, strict=True)), []), task.target_params
        )
        grads = torch.autograd.grad(value["loss"], leaves)
        params = TensorDict(
            {k: p.detach() - alpha * g for k, p, g in zip(keys, leaves, grads, strict=True)}, []
        )
    return params


def _outer_objective(loss, params, tasks, alpha, steps):
    """The oracle's scalar: sum_i L_query_i(theta - alpha * grad L_support_i(theta)), evaluated exactly."""
    total = 0.0
    for task in tasks:
        adapted = _inner(loss, params, task, alpha, steps)
        with torch.no_grad():
            total += loss.functional_loss(task.query, adapted, task.target_params)["loss"].item()
    return total


def _coordinates(params, per_group, groups):
    """A few random (key, flat index) coordinates from every module group."""
    chosen = []
    for group in sorted(set(groups.values())):
        keys = [k for k, g in groups.items() if g == group]
        for _ in range(per_group):
            key = keys[torch.randint(len(keys), ()).item()]
            chosen.append((key, torch.randint(params.get(key).numel(), ()).item()))
    return chosen


@pytest.mark.parametrize(
    "gamma, inner_steps, with_target",
    [
        # gamma = 0: the TD target is just the reward, so the losses are smooth in theta and the
        # oracle differentiates exactly what the meta-gradient does.
        (0.0, 1, False),
        (0.0, 2, False),
        # gamma > 0 with a fixed per-task target network: the bootstrap Q_target(tau', a*) is a
        # constant, apart from the max-plus argmax a* of the adapted online network, which is
        # piecewise constant and so does not change under a 1e-6 perturbation. (With the target
        # taken from theta itself the oracle would also differentiate the target, unlike TD.)
        (0.9, 1, True),
    ],
)
def test_second_order_meta_gradient_matches_central_finite_differences(gamma, inner_steps, with_target):
    loss = _loss(gamma=gamma, state_size=S)
    theta = _plain(loss.value_network_params)
    groups = parameter_group_map(loss)
    tasks = _tasks()
    if with_target:
        tasks = [
            MetaTask(t.support, t.query, theta.apply(lambda p: p + 0.3 * torch.randn_like(p))) for t in tasks
        ]
    alpha, eps = 0.5, 1e-6
    grads = maml_meta_gradient(loss, theta, tasks, alpha, inner_steps=inner_steps)
    coordinates = _coordinates(theta, 2, groups)
    assert {groups[k] for k, _ in coordinates} == {"encoder", "utility", "payoff", "state_value"}
    for key, index in coordinates:
        values = []
        for sign in (1.0, -1.0):
            shifted = theta.clone()
            shifted.get(key).view(-1)[index] += sign * eps
            values.append(_outer_objective(loss, shifted, tasks, alpha, inner_steps))
        finite_difference = (values[0] - values[1]) / (2 * eps)
        analytic = grads.get(key).view(-1)[index].item()
        assert analytic == pytest.approx(finite_difference, rel=1e-5, abs=1e-8), (key, index)


def _clipped_grads(loss, params, batch, target_params, clip):
    """d L(batch) / d params as a list, rescaled to global norm <= clip as clip_grad_norm_ does, and the norm."""
    keys = list(params.keys(True, True))
    leaves = [params.get(k).detach().requires_grad_(True) for k in keys]
    value = loss.functional_loss(batch, TensorDict(dict(zip(keys, leaves, strict=True)), []), target_params)
    grads = torch.autograd.grad(value["loss"], leaves)
    norm = math.sqrt(sum(float(g.pow(2).sum()) for g in grads))
    return [g * min(1.0, clip / (norm + 1e-6)) for g in grads], norm


def test_clipped_second_order_meta_gradient_matches_finite_differences_of_the_clipped_step():
    # One task, so the meta-gradient is clip(dJ/dtheta) for J(theta) = L_query(theta - alpha * clip(grad L_support)).
    loss = _loss(gamma=0.0, state_size=S)
    theta = _plain(loss.value_network_params)
    (task,) = _tasks(k=1)
    alpha, clip, eps = 0.5, 0.05, 1e-6
    keys = list(theta.keys(True, True))

    def objective(params):
        step, _ = _clipped_grads(loss, params, task.support, task.target_params, clip)
        adapted = TensorDict({k: params.get(k) - alpha * g for k, g in zip(keys, step, strict=True)}, [])
        with torch.no_grad():
            return loss.functional_loss(task.query, adapted, task.target_params)["loss"].item()

    _, inner_norm = _clipped_grads(loss, theta, task.support, task.target_params, clip)
    assert inner_norm > clip  # the inner clip binds
    finite_difference = {}
    for key in keys:
        flat = torch.zeros(theta.get(key).numel(), dtype=torch.float64)
        for index in range(flat.numel()):
            values = []
            for sign in (1.0, -1.0):
                shifted = theta.clone()
                shifted.get(key).view(-1)[index] += sign * eps
                values.append(objective(shifted))
            flat[index] = (values[0] - values[1]) / (2 * eps)
        finite_difference[key] = flat
    norm = math.sqrt(sum(float(g.pow(2).sum()) for g in finite_difference.values()))
    assert norm > clip  # the query clip binds too
    grads = maml_meta_gradient(loss, theta, [task], alpha, max_grad_norm=clip)
    for key in keys:
        expected = finite_difference[key] * min(1.0, clip / (norm + 1e-6))
        torch.testing.assert_close(grads.get(key).view(-1), expected, rtol=1e-4, atol=1e-9)
    unclipped = maml_meta_gradient(loss, theta, [task], alpha)
    assert not torch.allclose(grads.get(keys[0]), unclipped.get(keys[0]))


def test_max_grad_norm_bounds_every_task_s_contribution():
    loss = _loss(gamma=0.0, state_size=S)
    theta = _plain(loss.value_network_params)
    tasks = _tasks(k=3)
    grads = maml_meta_gradient(loss, theta, tasks, 0.5, first_order=True, max_grad_norm=0.01)
    total = math.sqrt(sum(float(g.pow(2).sum()) for g in grads.values(True, True)))
    assert 0 < total <= 3 * 0.01 + 1e-9
    with pytest.raises(ValueError, match="max_grad_norm=0"):
        maml_meta_gradient(loss, theta, tasks, 0.5, max_grad_norm=0)
    with pytest.raises(ValueError, match="max_grad_norm=-1"):
        maml_meta_gradient(loss, theta, tasks, 0.5, max_grad_norm=-1.0)


def test_first_order_is_the_query_gradient_at_the_adapted_parameters_and_differs_from_second_order():
    loss = _loss(hidden_size=4)
    theta = _plain(loss.value_network_params)
    tasks = _tasks()
    alpha = 0.5
    first = maml_meta_gradient(loss, theta, tasks, alpha, first_order=True)
    second = maml_meta_gradient(loss, theta, tasks, alpha)
    keys = list(theta.keys(True, True))
    expected = {k: torch.zeros_like(theta.get(k)) for k in keys}
    for task in tasks:
        adapted = _inner(loss, theta, task, alpha, 1)
        leaves = [adapted.get(k).requires_grad_(True) for k in keys]
        value = loss.functional_loss(task.query, TensorDict(dict(zip(keys, leaves, strict=True)), []))["loss"]
        for k, g in zip(keys, torch.autograd.grad(value, leaves), strict=True):
            expected[k] += g
    for k in keys:
        torch.testing.assert_close(first.get(k), expected[k], rtol=1e-10, atol=1e-12)
    difference = max((first.get(k) - second.get(k)).abs().max().item() for k in keys)
    scale = max(second.get(k).abs().max().item() for k in keys)
    assert difference > 1e-3 * scale
    # With alpha = 0 there is no inner step: both are the plain query gradient at theta.
    torch.testing.assert_close(
        maml_meta_gradient(loss, theta, tasks, 0.0), maml_meta_gradient(loss, theta, tasks, 0.0, True)
    )


def test_meta_gradient_leaves_its_inputs_alone():
    loss = _loss(hidden_size=4)
    before = _plain(loss.value_network_params)
    maml_meta_gradient(loss, loss.value_network_params, _tasks(k=1), 0.1)
    for k, p in loss.value_network_params.items(True, True):
        assert p.grad is None, k
        assert torch.equal(p.detach(), before.get(k)), k


def _moved(a, b, groups):
    """{group: [changed?] per parameter}."""
    out = {}
    for k, g in groups.items():
        out.setdefault(g, []).append(not torch.equal(a.get(k), b.get(k)))
    return out


@pytest.mark.parametrize(
    "rates, moving",
    [
        (MetaRates(alpha=0.1, beta=0.1, groups={"payoff": 0.0}), {"encoder", "utility", "state_value"}),
        (
            MetaRates(alpha=0.1, beta=0.0, groups={"payoff": 0.1, "encoder": 0.0, "state_value": 0.0}),
            {"payoff"},
        ),
    ],
    ids=["beta_p=0", "beta_u=beta_e=0"],
)
def test_a_zero_rate_freezes_its_module_bit_for_bit_and_the_others_move(rates, moving):
    loss = _loss(hidden_size=4, state_size=S)
    theta = _plain(loss.value_network_params)
    groups = parameter_group_map(loss)
    new = meta_step("fomaml", theta, rates, groups, loss=loss, tasks=_tasks())
    for group, changed in _moved(new, theta, groups).items():
        if group in moving:
            assert all(changed), group
        else:
            assert not any(changed), group


def test_meta_update_is_theta_minus_beta_g_per_group_by_hand():
    net = DCGValueNetwork(F, A, CoordinationGraph.full(3), hidden_size=4, state_size=S)
    loss = DCGLoss(net, delay_value=False)
    theta = _plain(loss.value_network_params)
    grads = theta.apply(torch.randn_like)
    before = theta.clone()
    rates = MetaRates(alpha=0.0, beta=0.5, groups={"payoff": 0.25, "encoder": 2.0, "state_value": 4.0})
    new = meta_update(theta, grads, rates, parameter_group_map(loss))
    beta = {"encoder": 2.0, "utility": 0.5, "payoff": 0.25, "state_value": 4.0}
    seen = 0
    for group, names in net.parameter_groups().items():
        for name in names:
            key = tuple(name.split("."))
            torch.testing.assert_close(new.get(key), theta.get(key) - beta[group] * grads.get(key))
            seen += 1
    assert seen == len(list(theta.keys(True, True))) and seen > 4
    # Not in place: the inputs are unchanged.
    assert all(torch.equal(theta.get(k), before.get(k)) for k in before.keys(True, True))


def test_distance_by_group_is_the_l2_norm_of_the_difference_within_each_group_by_hand():
    a = TensorDict(
        {
            ("e", "w"): torch.tensor([1.0, 2.0]),
            ("u", "w"): torch.tensor([[0.0, 3.0]]),
            ("u", "b"): torch.tensor([4.0]),
            ("p", "w"): torch.tensor([2.0]),
        },
        [],
    )
    b = TensorDict(
        {
            ("e", "w"): torch.tensor([1.0, 0.0]),
            ("u", "w"): torch.tensor([[0.0, 0.0]]),
            ("u", "b"): torch.tensor([0.0]),
            ("p", "w"): torch.tensor([2.0]),
        },
        [],
    )
    groups = {("e", "w"): "encoder", ("u", "w"): "utility", ("u", "b"): "utility", ("p", "w"): "payoff"}
    # encoder: |(0, 2)| = 2; utility: |(0, 3, 4)| = 5 (two tensors); payoff: 0; all: sqrt(4 + 25)
    assert distance_by_group(a, b, groups) == pytest.approx(
        {"encoder": 2.0, "utility": 5.0, "payoff": 0.0, "all": math.sqrt(29.0)}
    )
    with pytest.raises(ValueError, match="reference and groups have different keys"):
        distance_by_group(a, b.exclude(("p", "w")), groups)


def test_parameter_group_map_matches_the_network_names():
    loss = _loss(state_size=S)
    groups = parameter_group_map(loss)
    assert set(groups) == set(loss.value_network_params.keys(True, True))
    for group, names in loss.value_network.parameter_groups().items():
        for name in names:
            assert groups[tuple(name.split("."))] == group
    assert parameter_group_map(loss.value_network) == groups
    extra = _plain(loss.value_network_params)
    extra["module", "9", "weight"] = torch.zeros(1)
    with pytest.raises(ValueError, match=r"in no group \['module.9.weight'\]"):
        parameter_group_map(loss, extra)
    with pytest.raises(ValueError, match="missing"):
        parameter_group_map(loss, _plain(_loss().value_network_params))  # no state value head


def test_reptile_with_beta_one_returns_the_task_parameters_or_their_mean():
    loss = _loss(hidden_size=4, state_size=S)
    theta = _plain(loss.value_network_params)
    groups = parameter_group_map(loss)
    ones = MetaRates(alpha=0.0, beta=1.0, groups={"payoff": 1.0})
    # Far from theta and on another scale, so that theta + (theta_a - theta) would round off theta_a.
    task_a = theta.apply(lambda p: 100 * torch.randn_like(p))
    task_b = theta.apply(lambda p: p + torch.randn_like(p))
    single = reptile_update(theta, [task_a], ones, groups)
    for k in groups:
        assert torch.equal(single.get(k), task_a.get(k)), k
    pair = reptile_update(theta, [task_a, task_b], ones, groups)
    for k in groups:
        torch.testing.assert_close(pair.get(k), (task_a.get(k) + task_b.get(k)) / 2, rtol=0, atol=1e-15)
    # General rates, per group: theta + beta_g * mean_i(theta_i - theta).
    rates = MetaRates(alpha=0.0, beta=0.3, groups={"payoff": 0.2, "encoder": 0.7, "state_value": 0.0})
    mixed = reptile_update(theta, [task_a, task_b], rates, groups)
    for k, g in groups.items():
        mean_step = ((task_a.get(k) - theta.get(k)) + (task_b.get(k) - theta.get(k))) / 2
        torch.testing.assert_close(mixed.get(k), theta.get(k) + rates.for_group(g) * mean_step)
    assert all(torch.equal(mixed.get(k), theta.get(k)) for k, g in groups.items() if g == "state_value")


def test_meta_step_dispatches_by_mode():
    loss = _loss(hidden_size=4)
    theta = _plain(loss.value_network_params)
    groups = parameter_group_map(loss)
    # DCG's rates (payoff 0.8 * beta), so that the payoff group has a rate of its own.
    rates = MetaRates(alpha=0.2, beta=0.1).with_defaults(DCG().default_group_rates(0.1))
    tasks = _tasks(k=1)
    task_params = [theta.apply(lambda p: p + 1.0)]
    for mode, first_order in (("maml", False), ("fomaml", True)):
        expected = meta_update(theta, maml_meta_gradient(loss, theta, tasks, 0.2, first_order), rates, groups)
        got = meta_step(mode, theta, rates, groups, loss=loss, tasks=tasks)
        assert all(torch.equal(got.get(k), expected.get(k)) for k in groups), mode
    got = meta_step(MetaMode.REPTILE, theta, rates, groups, task_params=task_params)
    expected = reptile_update(theta, task_params, rates, groups)
    assert all(torch.equal(got.get(k), expected.get(k)) for k in groups)
    unchanged = meta_step("multitask", theta, rates, groups, task_params=task_params)
    assert all(torch.equal(unchanged.get(k), theta.get(k)) for k in groups)
    assert not MetaMode.MULTITASK.updates_meta_params and MetaMode("MAML") is MetaMode.MAML


def test_default_rates_follow_the_paper():
    # MetaRates gives every group beta; DCG's defaults give the payoff head 0.8 * beta (beta_p < beta_u).
    plain = MetaRates(alpha=0.1, beta=0.01)
    assert {plain.for_group(g) for g in ("encoder", "utility", "payoff", "state_value")} == {0.01}
    rates = plain.with_defaults(DCG().default_group_rates(plain.beta))
    assert 0 < rates.for_group("payoff") < rates.beta
    assert rates.for_group("payoff") == pytest.approx(0.8 * 0.01)
    assert (
        rates.for_group("encoder")
        == rates.for_group("state_value")
        == rates.for_group("utility")
        == rates.beta
    )
    assert {rates.for_group(g) for g in ("encoder", "utility", "state_value")} == {0.01}
    assert rates.alpha == 0.1 and plain.groups == {}  # with_defaults returns a new MetaRates
    # A rate the user names wins over the algorithm's default.
    named = MetaRates(alpha=0.1, beta=0.01, groups={"payoff": 0.002})
    assert named.with_defaults(DCG().default_group_rates(0.01)).for_group("payoff") == 0.002
    with pytest.raises(dataclasses.FrozenInstanceError):
        rates.alpha = 1.0


@pytest.mark.parametrize(
    "field, value",
    [
        ("alpha", -0.1),
        ("beta", math.inf),
        ("payoff", math.nan),
        ("encoder", -1),
        ("state_value", "0.1"),
    ],
)
def test_bad_rates_raise_value_errors_naming_the_field(field, value):
    if field in ("alpha", "beta"):
        kwargs, name = {"alpha": 0.1, "beta": 0.01, field: value}, f"MetaRates.{field}"
    else:
        kwargs, name = {"alpha": 0.1, "beta": 0.01, "groups": {field: value}}, f"MetaRates.groups[{field!r}]"
    with pytest.raises(ValueError, match=re.escape(f"{name}={value!r}; expected a finite rate >= 0")):
        MetaRates(**kwargs)


def test_bad_group_mappings_are_refused():
    with pytest.raises(ValueError, match=r"MetaRates\.groups=0\.1; expected a mapping"):
        MetaRates(alpha=0.1, beta=0.01, groups=0.1)
    with pytest.raises(ValueError, match=r"MetaRates\.groups=\{1: 0\.1\}; expected a mapping"):
        MetaRates(alpha=0.1, beta=0.01, groups={1: 0.1})


def test_a_mixer_group_gets_its_own_rate():
    # Group names are free: QMIX's loss has a "mixer" group, and the meta-update gives it its rate.
    loss = QMIX(QMIXConfig(hidden_size=8)).build(make_task("navigation", "2x2").make_env()).loss
    groups = parameter_group_map(loss)
    assert set(groups) == set(loss.value_network_params.keys(True, True))
    assert set(groups.values()) == {"encoder", "utility", "mixer"}
    mixer = {("mixer", *name.split(".")) for name, _ in loss.value_network.mixer.named_parameters()}
    assert mixer and {k for k, g in groups.items() if g == "mixer"} == mixer
    for group, keys in loss.parameter_groups().items():
        for key in keys:
            assert groups[key] == group
    theta = _plain(loss.value_network_params)
    grads = theta.apply(torch.randn_like)
    rates = MetaRates(alpha=0.0, beta=0.5, groups={"mixer": 0.125})
    assert rates.for_group("mixer") == 0.125
    new = meta_update(theta, grads, rates, groups)
    for key in groups:
        beta = 0.125 if key in mixer else 0.5
        torch.testing.assert_close(new.get(key), theta.get(key) - beta * grads.get(key))
    # Reptile too: theta + 0.125 * (theta_1 - theta) on the mixer, theta + 0.5 * (...) elsewhere.
    task = theta.apply(lambda p: p + torch.randn_like(p))
    moved = reptile_update(theta, [task], rates, groups)
    for key in groups:
        beta = 0.125 if key in mixer else 0.5
        torch.testing.assert_close(moved.get(key), theta.get(key) + beta * (task.get(key) - theta.get(key)))


def test_bad_inputs_raise_value_errors():
    loss = _loss()
    theta = _plain(loss.value_network_params)
    groups = parameter_group_map(loss)
    rates = MetaRates(alpha=0.1, beta=0.1)
    with pytest.raises(
        ValueError, match=r"mode='sgd'; expected one of \('maml', 'fomaml', 'reptile', 'multitask', 'mean'\)"
    ):
        MetaMode("sgd")
    with pytest.raises(ValueError, match="mode='reptil'"):
        meta_step("reptil", theta, rates, groups)
    with pytest.raises(ValueError, match="tasks is empty"):
        maml_meta_gradient(loss, theta, [], 0.1)
    with pytest.raises(ValueError, match="tasks is empty"):
        meta_step("maml", theta, rates, groups, loss=loss, tasks=[])
    with pytest.raises(ValueError, match="needs loss and tasks"):
        meta_step("fomaml", theta, rates, groups)
    with pytest.raises(ValueError, match="task_params is empty"):
        reptile_update(theta, [], rates, groups)
    with pytest.raises(ValueError, match="needs task_params"):
        meta_step("reptile", theta, rates, groups)
    with pytest.raises(ValueError, match="alpha=-0.5"):
        maml_meta_gradient(loss, theta, _tasks(k=1), -0.5)
    with pytest.raises(ValueError, match="inner_steps=0"):
        maml_meta_gradient(loss, theta, _tasks(k=1), 0.1, inner_steps=0)
    with pytest.raises(ValueError, match="a task is a TensorDict"):
        maml_meta_gradient(loss, theta, [_batch()], 0.1)
    with pytest.raises(
        ValueError, match="source is a object; expected a c3f loss or network with parameter_groups"
    ):
        parameter_group_map(object())
    with pytest.raises(ValueError, match="source is a dict"):
        parameter_group_map({"encoder": 1.0}, theta)
    with pytest.raises(ValueError, match="different keys"):
        meta_update(theta, theta, rates, dict(list(groups.items())[1:]))

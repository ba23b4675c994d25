"""DCGLoss and the plain-tensor DCG loss."""

import pytest
import torch
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators

from c3f.envs.matrix_games import CLIMBING_PAYOFF, MatrixGameEnv
from c3f.modules import CoordinationGraph, DCGValueNetwork, joint_q, max_plus
from c3f.objectives import DCGLoss, dcg_loss
from c3f.testing import fake_dcg_batch

N, A, F, S = 3, 4, 5, 6


def _batch(b=4, t=6):
    return fake_dcg_batch(b, t, n_agents=N, n_actions=A, observation_size=F, state_size=S)


def _net(graph=None, **kwargs):
    return DCGValueNetwork(F, A, graph or CoordinationGraph.full(N), hidden_size=8, **kwargs)


def _loss(net=None, **kwargs):
    """A DCGLoss with its target updater attached, as in training."""
    loss = DCGLoss(net or _net(), **kwargs)
    if loss.delay_value:
        SoftUpdate(loss, tau=0.01)
    return loss


def test_gradients_reach_every_module_and_never_the_target():
    net = _net(state_size=S)
    loss = _loss(net)
    loss(_batch())["loss"].backward()
    groups = net.parameter_groups()
    online = {".".join(k): v for k, v in loss.value_network_params.items(True, True)}
    assert set(groups) == {"encoder", "utility", "payoff", "state_value"}
    assert sorted(sum(groups.values(), [])) == sorted(online)
    for name in sum(groups.values(), []):
        assert online[name].grad is not None and online[name].grad.abs().sum() > 0, name
    targets = list(loss.target_value_network_params.items(True, True))
    assert len(targets) == len(online)
    for name, target in targets:
        assert not target.requires_grad and target.grad is None, name


def _manual_rollout(net, td):
    """Step-by-step oracle: the network run one step at a time, as when acting."""
    b, t = td.batch_size
    hidden = torch.zeros(b, N, net.encoder.hidden_size)
    now, nxt = [], []
    for k in range(t):
        step = td[:, k].select("agents", "state", "is_init", strict=False).clone()
        step["agents", "rnn_hidden"] = hidden
        out = net(step)
        hidden = out["next", "agents", "rnn_hidden"]
        now.append(out.select("agents", "payoffs", "state_value", strict=False))
        after = td[:, k]["next"].select("agents", "state", strict=False).clone()
        after["agents", "rnn_hidden"] = hidden
        nxt.append(net(after).select("agents", "payoffs", "state_value", strict=False))
    return torch.stack(now, 1), torch.stack(nxt, 1)


@pytest.mark.parametrize("state_value", [False, True])
def test_module_loss_equals_plain_tensor_loss_on_a_step_by_step_oracle(state_value):
    td = _batch()
    td["next", "terminated"][1, 3] = True
    td["next", "done"][1, 3] = True
    td["is_init"][1, 4] = True  # a new episode starts in the middle of sequence 1
    net = _net(state_size=S if state_value else None)
    loss_module = _loss(net)
    loss_module.make_value_estimator(gamma=0.9)
    # Perturb the target so that online and target networks differ.
    with torch.no_grad():
        for p in loss_module.target_value_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))
    out = loss_module(td)

    with torch.no_grad():
        now, nxt = _manual_rollout(net, td)
        with loss_module.target_value_network_params.to_module(net):
            _, nxt_target = _manual_rollout(net, td)
    expected = dcg_loss(
        now["agents", "utilities"],
        now["payoffs"],
        td["agents", "action"],
        td["next", "reward"],
        td["next", "terminated"],
        nxt["agents", "utilities"],
        nxt["payoffs"],
        nxt_target["agents", "utilities"],
        nxt_target["payoffs"],
        net.graph,
        gamma=0.9,
        next_action_mask=td["next", "agents", "action_mask"],
        state_value=now["state_value"] if state_value else None,
        next_target_state_value=nxt_target["state_value"] if state_value else None,
    )
    torch.testing.assert_close(out["loss"], expected, rtol=1e-5, atol=1e-5)


def test_time_limit_bootstraps_and_termination_does_not():
    net = _net()
    loss = DCGLoss(net, delay_value=False)
    loss.make_value_estimator(gamma=0.5)
    td = _batch(b=2, t=1)
    td["next", "reward"][:] = 1.0
    td["next", "done"][:] = True
    td["next", "terminated"][0] = True  # sample 0 terminated, sample 1 truncated
    td["next", "truncated"][1] = True
    targets = {}
    for i in range(2):
        targets[i] = loss(td[i : i + 1])["target_value"]
    assert targets[0].item() == pytest.approx(1.0)
    # truncated: 1 + 0.5 * Q(next, a*), with a* the max-plus action of the next step
    with torch.no_grad():
        _, nxt = _manual_rollout(net, td[1:2])
    u, p = nxt["agents", "utilities"][:, 0], nxt["payoffs"][:, 0]
    bootstrap = joint_q(u, p, net.graph, max_plus(u, p, net.graph))
    assert targets[1].item() == pytest.approx(1.0 + 0.5 * bootstrap.item(), abs=1e-5)


def test_padding_mask_is_honoured():
    net = _net()
    loss = _loss(net)
    td = _batch(b=3, t=5)
    mask = torch.ones(3, 5, dtype=torch.bool)
    mask[0, 3:] = False
    mask[2, 1:] = False
    td["collector", "mask"] = mask
    reference = loss(td)["loss"]
    # Whatever sits in the padding changes nothing -- not even unavailable actions everywhere.
    td["next", "reward"][~mask] = 1e6
    td["next", "agents", "action_mask"][~mask] = False
    td["agents", "observation"][0, 4] = 1e3  # after the last valid step of sequence 0
    torch.testing.assert_close(loss(td)["loss"], reference)
    td["next", "reward"][0, 0] += 1.0  # a valid step does change it
    assert not torch.allclose(loss(td)["loss"], reference)


def test_input_tensordict_is_not_modified():
    td = _batch()
    before = td.clone()
    _loss()(td)
    assert set(td.keys(True, True)) == set(before.keys(True, True))
    assert (td == before).all()


def test_set_keys_renames_what_the_loss_reads():
    td = _batch()
    td.rename_key_(("next", "reward"), ("next", "team_reward"))
    loss = _loss()
    with pytest.raises(ValueError, match=r"lacks the entries \[\('next', 'reward'\)\]"):
        loss(td)
    loss.set_keys(reward="team_reward")
    assert torch.isfinite(loss(td)["loss"])
    assert ("next", "team_reward") in loss.in_keys


def _changed(a, b):
    return [not torch.equal(x, y) for x, y in zip(a.values(True, True), b.values(True, True), strict=True)]


def test_soft_update_moves_target_parameters_towards_the_online_ones():
    loss = DCGLoss(_net())
    updater = SoftUpdate(loss, tau=0.5)
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    before = loss.target_value_network_params.clone()
    loss(_batch())["loss"].backward()
    optim.step()
    assert not any(_changed(loss.target_value_network_params, before))  # only the updater moves them
    updater.step()
    online = loss.value_network_params.data
    for (_, new), (_, old), (_, src) in zip(
        loss.target_value_network_params.items(True, True),
        before.items(True, True),
        online.items(True, True),
        strict=True,
    ):
        torch.testing.assert_close(new, 0.5 * old + 0.5 * src)
    assert any(_changed(loss.target_value_network_params, before))


def test_hard_update_copies_the_online_parameters_every_interval():
    loss = DCGLoss(_net())
    updater = HardUpdate(loss, value_network_update_interval=2)
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    before = loss.target_value_network_params.clone()
    loss(_batch())["loss"].backward()
    optim.step()
    for _ in range(2):  # HardUpdate copies when its step counter reaches the interval
        updater.step()
        assert not any(_changed(loss.target_value_network_params, before))
    updater.step()
    online = loss.value_network_params.data
    for (_, new), (_, src) in zip(
        loss.target_value_network_params.items(True, True), online.items(True, True), strict=True
    ):
        assert torch.equal(new, src)
    assert any(_changed(loss.target_value_network_params, before))


@pytest.mark.parametrize("estimator", [ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda])
def test_value_estimators(estimator):
    loss = _loss()
    loss.make_value_estimator(estimator, gamma=0.9)
    out = loss(_batch())
    assert torch.isfinite(out["loss"])
    with pytest.raises(ValueError, match="value_type"):
        loss.make_value_estimator(ValueEstimators.GAE)


def test_bad_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="value_network"):
        DCGLoss(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="loss_function='huber'"):
        DCGLoss(_net(), loss_function="huber")
    with pytest.raises(ValueError, match=r"batch size \(4,\)"):
        _loss()(_batch()[:, 0])
    g = CoordinationGraph.full(2)
    u, p = torch.zeros(4, 2, 3), torch.zeros(4, 1, 3, 3)
    a = torch.zeros(4, 2, dtype=torch.long)
    with pytest.raises(ValueError, match=r"rewards has shape \(3,\)"):
        dcg_loss(u, p, a, torch.ones(3), torch.zeros(4, dtype=torch.bool), u, p, u, p, g)
    with pytest.raises(ValueError, match="terminated has dtype"):
        dcg_loss(u, p, a, torch.ones(4), torch.zeros(4), u, p, u, p, g)
    with pytest.raises(ValueError, match="gamma=1.5"):
        dcg_loss(u, p, a, torch.ones(4), torch.zeros(4, dtype=torch.bool), u, p, u, p, g, gamma=1.5)


def _learn_climbing_game(graph, steps=150):
    """DCG on the climbing game from uniformly random joint actions; returns the greedy joint action."""
    env = MatrixGameEnv(CLIMBING_PAYOFF, batch_size=[900])
    data = env.rollout(1, break_when_any_done=False)  # [900, 1]: one-step episodes
    data["agents", "action"] = (
        torch.cartesian_prod(torch.arange(3), torch.arange(3)).repeat(100, 1).unsqueeze(1)
    )
    data["next", "reward"] = env.payoff[data["agents", "action"][..., 0], data["agents", "action"][..., 1]]
    data["next", "reward"] = data["next", "reward"].unsqueeze(-1)
    net = DCGValueNetwork(1, 3, graph, hidden_size=16)
    loss = DCGLoss(net, delay_value=False)
    optim = torch.optim.Adam(loss.parameters(), lr=0.03)
    for _ in range(steps):
        loss_value = loss(data)["loss"]
        optim.zero_grad()
        loss_value.backward()
        optim.step()
    td = net(env.reset()[:1])
    u, p = td["agents", "utilities"], td["payoffs"]
    action = max_plus(u, p, graph)
    return tuple(action[0].tolist()), joint_q(u, p, graph, action).item()


def test_climbing_game_dcg_finds_the_optimum_and_vdn_the_known_suboptimum():
    action, value = _learn_climbing_game(CoordinationGraph.full(2))
    assert action == (0, 0)
    assert value == pytest.approx(11.0, abs=0.5)
    vdn_action, _ = _learn_climbing_game(CoordinationGraph.empty(2))
    assert vdn_action == (2, 2)


def test_dcg_builds_its_loss_with_the_compiled_max_plus_only_when_told():
    from c3f.algorithms import DCG, DCGConfig
    from c3f.envs import make_task

    env = make_task("matrix", "climbing").make_env()
    assert (
        DCG(DCGConfig(hidden_size=8, compile_max_plus=True)).build(env).loss.max_plus_kwargs["compile"]
        is True
    )
    assert DCG(DCGConfig(hidden_size=8)).build(env).loss.max_plus_kwargs["compile"] is False


def _spy_on_the_compiled_max_plus(monkeypatch) -> list:
    """Counts the calls of the compiled max-plus (a test of it that never ran it proves nothing)."""
    from c3f.modules import maxplus

    calls, get_compiled = [], maxplus._get_compiled_solve

    def spied():
        compiled = get_compiled()

        def solve(*args):
            calls.append(1)
            return compiled(*args)

        return solve

    monkeypatch.setattr(maxplus, "_get_compiled_solve", spied)
    return calls


@pytest.mark.slow
def test_the_compiled_bootstrap_gives_the_eager_loss_and_gradients(monkeypatch):
    """``DCGLoss(compile=True)`` (seconds to compile): the same loss and gradients as the eager
    loss on the same network, target parameters and batch (random values: no near-ties)."""
    calls = _spy_on_the_compiled_max_plus(monkeypatch)
    torch.manual_seed(0)
    net = _net(state_size=S)
    eager, compiled = _loss(net), _loss(net, compile=True)
    compiled.target_value_network_params.update_(eager.target_value_network_params)
    td = _batch(b=6, t=9)
    outs = {}
    for name, loss in (("eager", eager), ("compiled", compiled)):
        out = loss(td.clone())
        grads = torch.autograd.grad(out["loss"], list(loss.value_network_params.values(True, True)))
        outs[name] = (out["target_value"], out["loss"].detach(), grads)
    (t_e, l_e, g_e), (t_c, l_c, g_c) = outs["eager"], outs["compiled"]
    torch.testing.assert_close(t_c, t_e, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(l_c, l_e, rtol=1e-5, atol=1e-6)
    for a, b in zip(g_c, g_e, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert calls == [1]  # the compiled loss's bootstrap, once; the eager loss's, never


@pytest.mark.slow
def test_a_training_run_with_the_compiled_max_plus_matches_the_eager_run(monkeypatch):
    """``DCGConfig(compile_max_plus=True)`` through a whole (tiny) training run: the same returns
    and parameters as the eager run (its bootstrap actions agree but for near-ties, which random
    values do not produce)."""
    from c3f.algorithms import DCG, DCGConfig
    from c3f.envs import make_task
    from c3f.meta import SubTaskTrainer, TrainerConfig

    calls = _spy_on_the_compiled_max_plus(monkeypatch)
    task = make_task("navigation", "I").replace_config(max_steps=6)
    config = TrainerConfig(batch_episodes=2, buffer_episodes=8, target_update_episodes=3)
    runs = [
        SubTaskTrainer(
            task, DCG(DCGConfig(hidden_size=8, compile_max_plus=c)), config, episodes=6, seed=1
        ).run()
        for c in (False, True)
    ]
    assert len(calls) == 5  # one bootstrap per update: episodes 2..6 of the compiled run
    assert runs[0].episode_returns == runs[1].episode_returns
    for key, value in runs[0].params.items(True, True):
        torch.testing.assert_close(runs[1].params.get(key), value, rtol=1e-4, atol=1e-5)


# -- padded episodes: the bootstrap at real steps only ----------------------------------------------
LENGTHS, STORED = [7, 4, 2, 5], 8  # episode 0 terminates, the others are cut by the time limit


def _spy_on_max_plus_states(monkeypatch) -> list[int]:
    """The number of states of each max-plus call the loss makes."""
    import c3f.objectives.dcg as dcg_module

    states, solve = [], dcg_module.max_plus

    def spied(utilities, *args, **kwargs):
        states.append(utilities.shape[:-2].numel())
        return solve(utilities, *args, **kwargs)

    monkeypatch.setattr(dcg_module, "max_plus", spied)
    return states


def _full_batch_loss(net, loss, td, gamma, n_steps):
    """The oracle: every step's bootstrap value (the padded ones too) by max-plus over the whole
    batch, from a step-by-step rollout of the online and the target network, then the n-step
    targets of :func:`n_step_target` and the masked mean."""
    from c3f.objectives import masked_td_loss, n_step_target
    from c3f.objectives.dcg import dcg_bootstrap_value

    with torch.no_grad():
        _, nxt = _manual_rollout(net, td)
        with loss.target_value_network_params.to_module(net):
            _, nxt_target = _manual_rollout(net, td)
    now, _ = _manual_rollout(net, td)
    mask = td["collector", "mask"]
    available = td["next", "agents", "action_mask"] | ~mask[..., None, None]
    next_value = dcg_bootstrap_value(
        nxt["agents", "utilities"],
        nxt["payoffs"],
        nxt_target["agents", "utilities"],
        nxt_target["payoffs"],
        net.graph,
        available,
    )
    flags = [td["next", key].squeeze(-1) for key in ("reward", "done", "terminated")]
    target = n_step_target(flags[0], next_value, *flags[1:], gamma=gamma, n_steps=n_steps)
    q_taken = joint_q(now["agents", "utilities"], now["payoffs"], net.graph, td["agents", "action"])
    return masked_td_loss(q_taken, target, mask), target


@pytest.mark.parametrize("n_steps", [1, 3])
def test_the_bootstrap_is_solved_at_the_real_steps_alone_and_gives_the_whole_batch_loss(monkeypatch, n_steps):
    from c3f.testing import padded_episodes

    torch.manual_seed(0)
    td = padded_episodes(LENGTHS, STORED, n_agents=N, n_actions=A, observation_size=F)
    net = _net()
    loss = _loss(net)
    if n_steps == 1:
        loss.make_value_estimator(gamma=0.9)
    else:
        loss.make_value_estimator("nstep", gamma=0.9, n_steps=n_steps)
    with torch.no_grad():  # target parameters unlike the online ones
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    states = _spy_on_max_plus_states(monkeypatch)
    out = loss(td)
    assert states == [sum(LENGTHS)]  # one max-plus, over the 18 real steps of the 32 stored

    expected, target = _full_batch_loss(net, loss, td, 0.9, n_steps)
    mask = td["collector", "mask"]
    torch.testing.assert_close(out["loss"], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["target_value"], target[mask].mean(), rtol=1e-5, atol=1e-6)
    params = list(loss.value_network_params.values(True, True))
    got = torch.autograd.grad(out["loss"], params, allow_unused=True)
    want = torch.autograd.grad(expected, list(net.parameters()), allow_unused=True)
    named = dict(zip((".".join(k) for k in loss.value_network_params.keys(True, True)), got, strict=True))
    for (name, _), g in zip(net.named_parameters(), want, strict=True):
        torch.testing.assert_close(named[name], g, rtol=1e-4, atol=1e-6)


def _whole_batch_bootstrap(self, inputs, batch, mask, done):
    """``DCGLoss._bootstrap_value`` without the selection of real steps (the oracle)."""
    from c3f.objectives.dcg import dcg_bootstrap_value

    return dcg_bootstrap_value(*inputs[:4], self.graph, *inputs[4:], **self.max_plus_kwargs)


def _loss_and_grads(loss, td):
    out = loss(td)
    return out, torch.autograd.grad(out["loss"], list(loss.value_network_params.values(True, True)))


def test_the_real_steps_bootstrap_keeps_the_edge_mask_and_the_state_value(monkeypatch):
    """DCG-S on a dynamic graph: the rows solved carry their own active edges and state values."""
    from c3f.testing import padded_episodes

    torch.manual_seed(0)
    td = padded_episodes(LENGTHS, STORED, n_agents=N, n_actions=A, observation_size=F, seed=3)
    g = torch.Generator().manual_seed(4)
    for key in ("state", ("next", "state")):
        td[key] = torch.randn(*td.shape, S, generator=g)
    adjacency = torch.rand(*td.shape, N, N, generator=g) < 0.5
    td["agents", "adjacency"] = adjacency | adjacency.transpose(-1, -2)
    td["next", "agents", "adjacency"] = td["agents", "adjacency"].roll(1, 1)
    loss = _loss(_net(state_size=S), use_edge_mask=True)
    loss.make_value_estimator("nstep", gamma=0.9, n_steps=3)
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.3 * torch.randn_like(p))
    states = _spy_on_max_plus_states(monkeypatch)
    out, grads = _loss_and_grads(loss, td)
    assert states == [sum(LENGTHS)]
    monkeypatch.setattr(DCGLoss, "_bootstrap_value", _whole_batch_bootstrap)
    expected, expected_grads = _loss_and_grads(loss, td)
    assert states == [sum(LENGTHS), len(LENGTHS) * STORED]
    for key in ("loss", "target_value", "td_error_abs"):
        torch.testing.assert_close(out[key], expected[key], rtol=1e-6, atol=1e-7)
    for a, b in zip(grads, expected_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_padding_after_a_step_that_is_not_done_solves_the_whole_batch(monkeypatch):
    """A slice of an episode (a real step before padding that is not done): an n-step target reads
    on into the padding, so the bootstrap is the whole batch's, as before."""
    from c3f.testing import padded_episodes

    td = padded_episodes(LENGTHS, STORED, n_agents=N, n_actions=A, observation_size=F)
    td["next", "done"][1, LENGTHS[1] - 1] = False  # episode 1 continues beyond its last stored step
    td["next", "truncated"][1, LENGTHS[1] - 1] = False
    loss = _loss()
    loss.make_value_estimator("nstep", gamma=0.9, n_steps=3)
    states = _spy_on_max_plus_states(monkeypatch)
    out = loss(td)
    monkeypatch.setattr(DCGLoss, "_bootstrap_value", _whole_batch_bootstrap)
    assert states == [len(LENGTHS) * STORED]
    torch.testing.assert_close(out["loss"], loss(td)["loss"], rtol=0, atol=0)

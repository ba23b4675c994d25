"""UPDeT's agent network against independent oracles: a loop-by-loop attention, entity
permutations, absent entities, step-by-step rollouts, batched vs unbatched, the env layouts."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from c3f.envs.conventions import EntitySlots, observation_entities
from c3f.envs.navigation import TASKS, NavigationEnv
from c3f.envs.skirmish.core import SkirmishCore
from c3f.envs.skirmish.scenario import SkirmishScenario
from c3f.modules.updet import EntityTransformerEncoder, UPDeTAgentNetwork, WideSelfAttention


def test_wide_attention_is_the_loop_by_loop_formula():
    torch.manual_seed(0)
    e, h, k = 5, 3, 4
    attention = WideSelfAttention(e, h)
    x = torch.randn(2, k, e)
    mask = torch.tensor([[True, True, False, True], [True, True, True, True]])
    with torch.no_grad():
        _check_attention(attention, x, mask, e, h, k)


def _check_attention(attention, x, mask, e, h, k):
    out = attention(x, mask)
    wq, wk, wv = (w.view(h, e, e) for w in attention.qkv.weight.chunk(3, dim=0))
    for b in range(2):
        heads = []
        for head in range(h):
            q, key, v = x[b] @ wq[head].T, x[b] @ wk[head].T, x[b] @ wv[head].T
            rows = []
            for i in range(k):
                scores = [float(q[i] @ key[j]) / math.sqrt(e) if mask[b, j] else -math.inf for j in range(k)]
                top = max(scores)
                weights = [math.exp(s - top) for s in scores]
                total = sum(weights)
                rows.append(sum((w / total) * v[j] for j, w in enumerate(weights)))
            heads.append(torch.stack(rows))
        expected = attention.unify(torch.cat(heads, dim=-1))
        torch.testing.assert_close(out[b], expected, atol=1e-6, rtol=1e-5)


def _navigation_net(**kwargs):
    config = TASKS["I"]
    entities = config.observation_entities()
    return UPDeTAgentNetwork(entities, config.obs_dim, 5, embed_dim=16, **kwargs), entities, config.obs_dim


def _obs(entities, obs_size, *shape):
    """Random observations whose presence features are 0 or 1."""
    obs = torch.randn(*shape, obs_size)
    for slots in entities.values():
        if slots.presence is not None:
            for i in range(slots.count):
                obs[..., slots.start + i * slots.size + slots.presence] = torch.randint(0, 2, shape).float()
    return obs


def _td(obs, hidden=None):
    agents = {"observation": obs}
    if hidden is not None:
        agents["rnn_hidden"] = hidden
    return TensorDict({"agents": TensorDict(agents, obs.shape[:-1])}, obs.shape[:-2])


def _block(slots, i):
    return slice(slots.start + i * slots.size, slots.start + (i + 1) * slots.size)


def test_permuting_teammates_permutes_their_tokens_and_leaves_q_and_hidden_unchanged():
    torch.manual_seed(0)
    net, entities, f = _navigation_net()
    obs = _obs(entities, f, 6, 5)
    mates = entities["teammates"]
    perm = [2, 0, 3, 1]
    permuted = obs.clone()
    for new, old in enumerate(perm):
        permuted[..., _block(mates, new)] = obs[..., _block(mates, old)]
    hidden = torch.randn(6, 5, 16)
    a, b = net(_td(obs, hidden)), net(_td(permuted, hidden))
    torch.testing.assert_close(a["agents", "action_value"], b["agents", "action_value"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        a["next", "agents", "rnn_hidden"], b["next", "agents", "rnn_hidden"], atol=1e-5, rtol=1e-5
    )
    # token order: self, ranges, targets (max_targets), teammates
    first = 1 + 1 + entities["targets"].count
    tokens_a, tokens_b = a["agents", "tokens"], b["agents", "tokens"]
    torch.testing.assert_close(
        tokens_b[..., first : first + 4, :],
        tokens_a[..., first + torch.tensor(perm), :],
        atol=1e-5,
        rtol=1e-5,
    )
    # and a mutation of the oracle: the Q-values do depend on the teammates
    moved = obs.clone()
    moved[..., mates.start + 1 : mates.start + 3] += 1.0
    moved[..., mates.start] = 1.0
    assert not torch.allclose(
        net(_td(moved, hidden))["agents", "action_value"], a["agents", "action_value"], atol=1e-4
    )


def test_an_absent_entity_s_features_do_not_matter():
    torch.manual_seed(1)
    net, entities, f = _navigation_net()
    obs = _obs(entities, f, 4, 5)
    targets = entities["targets"]
    block = _block(targets, 3)
    obs[..., targets.start + 3 * targets.size + targets.presence] = 0.0  # target 3 padded
    other = obs.clone()
    other[..., block.start : block.start + 2] = torch.randn(4, 5, 2) * 5
    q, q_other = (net(_td(o))["agents", "action_value"] for o in (obs, other))
    torch.testing.assert_close(q, q_other, atol=1e-6, rtol=1e-6)
    present = obs.clone()
    present[..., targets.start + 3 * targets.size + targets.presence] = 1.0
    assert not torch.allclose(net(_td(present))["agents", "action_value"], q, atol=1e-4)


def test_sequence_mode_is_the_step_by_step_rollout_across_resets():
    torch.manual_seed(2)
    net, entities, f = _navigation_net(last_action=True)
    b, t, n = 3, 6, 5
    obs = _obs(entities, f, b, t, n)
    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True  # an episode reset inside the sequence
    prev = torch.nn.functional.one_hot(torch.randint(0, 5, (b, t, n)), 5).float()
    seq = _td(obs)
    seq["agents", "prev_action"] = prev
    seq["is_init"] = is_init
    seq["agents", "rnn_hidden"] = torch.randn(b, t, n, 16)  # only t = 0 is read, and reset there
    with set_recurrent_mode(True):
        out = net(seq.clone())["agents", "action_value"]
    hidden = torch.zeros(b, n, 16)
    for step in range(t):
        td = _td(obs[:, step], hidden)
        td["agents", "prev_action"] = prev[:, step]
        td["is_init"] = is_init[:, step]
        td = net(td)
        torch.testing.assert_close(out[:, step], td["agents", "action_value"], atol=1e-5, rtol=1e-5)
        hidden = td["next", "agents", "rnn_hidden"]


def test_batched_is_unbatched():
    torch.manual_seed(3)
    net, entities, f = _navigation_net()
    obs = _obs(entities, f, 4, 5)
    batched = net(_td(obs))["agents", "action_value"]
    for i in range(4):
        single = net(_td(obs[i]))["agents", "action_value"]
        torch.testing.assert_close(batched[i], single, atol=1e-6, rtol=1e-6)


def test_skirmish_enemy_tokens_give_the_attack_q_values():
    core = SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s4z"))
    entities = core.observation_entities()
    torch.manual_seed(4)
    net = UPDeTAgentNetwork(entities, core.obs_size, core.n_actions, embed_dim=16)
    obs = _obs(entities, core.obs_size, 3, 5)
    enemies = entities["enemies"]
    perm = torch.randperm(enemies.count)
    permuted = obs.clone()
    for new, old in enumerate(perm.tolist()):
        permuted[..., _block(enemies, new)] = obs[..., _block(enemies, old)]
    q, q_perm = (net(_td(o))["agents", "action_value"] for o in (obs, permuted))
    assert q.shape == (3, 5, core.n_actions) == (3, 5, 6 + enemies.count)
    torch.testing.assert_close(q_perm[..., :6], q[..., :6], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(q_perm[..., 6:], q[..., 6 + perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "make",
    [
        lambda: (TASKS["V"].observation_entities(), TASKS["V"].obs_dim),
        lambda: (lambda c: (c.observation_entities(), c.obs_size))(
            SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s4z", obs_last_action=True))
        ),
    ],
    ids=["navigation", "skirmish"],
)
def test_entity_blocks_partition_the_observation(make):
    entities, size = make()
    covered = sorted(i for s in entities.values() for i in range(s.start, s.start + s.count * s.size))
    assert covered == list(range(size))


def test_the_envs_describe_their_entities():
    env = NavigationEnv(TASKS["I"])
    assert observation_entities(env) == TASKS["I"].observation_entities()
    with pytest.raises(ValueError, match=r"has no observation_entities\(\)"):
        observation_entities(object())


def test_bad_entities_are_refused():
    with pytest.raises(ValueError, match=r"entities\['self'\]=None; expected one always-present block"):
        EntityTransformerEncoder({"others": EntitySlots(0, 2, 2)}, 4)
    with pytest.raises(
        ValueError, match=r"entities\['x'\]=.* ends at 10; expected blocks inside the observation of size 8"
    ):
        EntityTransformerEncoder({"self": EntitySlots(0, 1, 2), "x": EntitySlots(2, 4, 2)}, 8)
    with pytest.raises(ValueError, match=r"entities\['x'\].presence=2; expected None or in \[0, 2\)"):
        EntityTransformerEncoder({"self": EntitySlots(0, 1, 2), "x": EntitySlots(2, 3, 2, presence=2)}, 8)
    with pytest.raises(ValueError, match=r"entity actions start at 3; expected 4"):
        UPDeTAgentNetwork({"self": EntitySlots(0, 1, 2), "x": EntitySlots(2, 3, 2, first_action=3)}, 8, 7)
    with pytest.raises(ValueError, match=r"heads=0; expected an int >= 1"):
        EntityTransformerEncoder({"self": EntitySlots(0, 1, 2)}, 2, heads=0)


def test_the_hidden_token_carries_history():
    # the same observation at t = 1 after different observations at t = 0: different Q-values
    torch.manual_seed(5)
    net, entities, f = _navigation_net()
    first, other_first, second = (_obs(entities, f, 2, 5) for _ in range(3))
    q = []
    for start in (first, other_first):
        td = net(_td(start, torch.zeros(2, 5, 16)))
        hidden = td["next", "agents", "rnn_hidden"]
        assert hidden.abs().sum() > 0
        q.append(net(_td(second, hidden))["agents", "action_value"])
    assert not torch.allclose(q[0], q[1], atol=1e-4)

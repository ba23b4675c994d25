"""The losses' one pass over ``T + 1`` steps (``EpisodeTDLoss._values``) gives what the two passes
give -- the sequence at ``t``, then one step on ``"next"`` -- and falls back to them where the
sequence is not one stream."""

from contextlib import contextmanager

import pytest
import torch

from c3f.algorithms import ALGORITHMS, make_algorithm
from c3f.envs import make_task
from c3f.meta import SubTaskTrainer, TrainerConfig
from c3f.meta.training import make_target_updater

TASK = make_task("navigation", "2x2").replace_config(max_steps=6, crash_on_collision=True)
TRAINER = TrainerConfig(batch_episodes=2, buffer_episodes=8, episodes_per_poll=4, target_update="polyak")


def _tuple(key):
    return (key,) if isinstance(key, str) else tuple(key)


def _inputs(loss, td):
    """The network's inputs at ``t`` and at ``t + 1``, as ``_values`` selects them."""
    return (
        td.select(*loss._network_in_keys, strict=False),
        td.get("next").select(*loss._network_in_keys, strict=False),
    )


@contextmanager
def _two_passes_only(loss):
    """The two-pass reference: ``_values`` as it runs where the one pass does not apply."""
    original = type(loss)._extended_sequence
    type(loss)._extended_sequence = lambda self, *args: None
    try:
        yield
    finally:
        type(loss)._extended_sequence = original


@pytest.fixture(scope="module", params=sorted(ALGORITHMS))
def setup(request):
    name = request.param
    algorithm = make_algorithm(name, hidden_size=8)
    result = SubTaskTrainer(TASK, algorithm, TRAINER, episodes=4, seed=1).run()
    parts = algorithm.build(TASK.make_env())
    make_target_updater(parts.loss, TRAINER)
    return parts.loss, result.replay_buffer[:4], result.params


def test_one_pass_equals_two_passes(setup):
    loss, batch, params = setup
    assert loss._extended_sequence(batch, *_inputs(loss, batch)) is not None
    current, nxt = loss._sequence_values(batch, params)
    with _two_passes_only(loss):
        ref_current, ref_next = loss._sequence_values(batch, params)
    mask = batch.get(("collector", "mask"))
    inputs = {_tuple(k) for k in loss._network_in_keys}
    outputs = [k for k in ref_current.keys(True, True) if _tuple(k) not in inputs and _tuple(k)[0] != "next"]
    assert outputs  # e.g. the histories, utilities and payoffs, or the agents' action values
    for key in outputs:
        torch.testing.assert_close(current.get(key)[mask], ref_current.get(key)[mask], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(nxt.get(key)[mask], ref_next.get(key)[mask], rtol=1e-5, atol=1e-5)
        assert not nxt.get(key).requires_grad
    # and so the loss
    one = loss.functional_loss(batch, params, params)
    with _two_passes_only(loss):
        two = loss.functional_loss(batch, params, params)
    torch.testing.assert_close(one["loss"], two["loss"], rtol=1e-5, atol=1e-6)


def test_a_reset_inside_or_a_broken_stream_falls_back(setup):
    loss, batch, params = setup
    network_input, next_input = _inputs(loss, batch)
    reset = network_input.clone()
    reset["is_init"][:, 2] = True
    assert loss._extended_sequence(batch, reset, next_input) is None
    broken = next_input.clone()
    obs = broken.get(("agents", "observation"))
    obs[0, 0] += 1.0  # x'_0 != x_1 at a real step
    assert loss._extended_sequence(batch, network_input, broken) is None

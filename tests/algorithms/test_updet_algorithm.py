"""UPDeT as an algorithm: tokens from each env family's layout, either mixer, a collector run."""

import pytest
import torch
from torchrl.objectives import SoftUpdate

from c3f.algorithms import UPDeT, UPDeTConfig
from c3f.envs import make_task
from c3f.envs.skirmish import SkirmishEnv


@pytest.mark.parametrize("mixer, kind", [("qmix", "QMixer"), ("vdn", "SumMixer")])
def test_updet_on_skirmish_decouples_the_attack_actions(mixer, kind):
    env = SkirmishEnv("2s3z_vs_2s4z", batch_size=[2], seed=0)
    torch.manual_seed(0)
    parts = UPDeT(UPDeTConfig(hidden_size=8, mixer=mixer)).build(env)
    assert parts.loss.mixer_kind == kind
    acting = parts.acting_env(env, 5)
    rollout = acting.rollout(5, parts.policy, break_when_any_done=False)
    q = rollout["agents", "action_value"]
    assert q.shape[-1] == env.core.n_actions == 6 + 6
    mask = rollout["agents", "action_mask"]
    taken = rollout["agents", "action"]
    assert mask.gather(-1, taken.unsqueeze(-1)).all()  # every action taken was available
    SoftUpdate(parts.loss, tau=0.01)
    loss = parts.loss(rollout)
    assert torch.isfinite(loss["loss"])


def test_updet_network_fields_decide_compatibility():
    base = UPDeT(UPDeTConfig(hidden_size=8))
    assert base.compatible(base.replace(eps_start=0.3))
    assert not base.compatible(base.replace(depth=1))
    assert not base.compatible(base.replace(mixer="vdn"))
    parts = base.build(make_task("navigation", "2x2").make_env())
    assert sorted(parts.loss.parameter_groups()) == ["encoder", "mixer", "utility"]

import pytest
import torch


@pytest.fixture(autouse=True)
def _seed_and_restore_rng():
    """Every test starts from the same global RNG state and leaves no RNG leak behind."""
    state = torch.random.get_rng_state()
    torch.manual_seed(0)
    yield
    torch.random.set_rng_state(state)

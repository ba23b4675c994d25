import pytest
import torch

# One intra-op thread: results do not depend on the machine's core count, and a 2-core machine
# shared by parallel test runs does not thrash (OpenMP spin-waits make small ops 100x slower).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_and_restore_rng():
    """Every test starts from the same global RNG state and leaves no RNG leak behind."""
    state = torch.random.get_rng_state()
    torch.manual_seed(0)
    yield
    torch.random.set_rng_state(state)

import os

import pytest
import torch

# Two-core machines: one intra-op thread per test process avoids oversubscription.
torch.set_num_threads(int(os.environ.get("TORCHBTF_TEST_THREADS", "1")))


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)

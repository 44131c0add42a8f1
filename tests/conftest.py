import os
from pathlib import Path

import pytest

SHARED_ASSETS = Path(__file__).resolve().parents[1].parent / "shared" / "assets"
if "VLA_BENCH_ASSETS" not in os.environ and SHARED_ASSETS.exists():
    os.environ["VLA_BENCH_ASSETS"] = str(SHARED_ASSETS)

TOY = "vla_bench.testing:ToySuite"
EXPERT = "vla_bench.testing:ToyExpert"


@pytest.fixture
def results_dir(tmp_path):
    return tmp_path / "results"


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread(request):
    """Tiny torch models on a 2-core machine: thread contention costs up to 10x, so udvla tests use one."""
    if request.node.get_closest_marker("udvla") is None:
        yield
        return
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

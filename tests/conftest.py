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

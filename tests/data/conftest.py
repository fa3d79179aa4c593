"""Generated data shared by the generator's tests (test_generate, test_shard, test_faults).

Generating on highway-env costs seconds per clip and a process start per road family, so each dataset
below is generated once per session; a test that changes one copies it first.
"""

import pytest

from torchrl_riskworld.data.generation import generate


@pytest.fixture(scope="session")
def one_per_type(tmp_path_factory):
    """``generate(out, 1, seed=0, workers=1, render=False)``: one clip of each scenario type, unsharded."""
    out = tmp_path_factory.mktemp("generated") / "one_per_type"
    counts = generate(out, 1, seed=0, workers=1, render=False, progress=False)
    assert counts.get("written", 0) + counts.get("failed", 0) == 4
    return out

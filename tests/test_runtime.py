import sys

import pytest

from safeswarm.env import LandingEnv
from safeswarm.evaluation.runner import run_episodes
from safeswarm.policies import resolve
from safeswarm.runtime import release_compiled_programs_if_crowded
from safeswarm.safety import SafetyConfig
from safeswarm.scenario import load


def _mappings() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="memory mappings are counted in /proc")
def test_compiled_programs_are_released_and_their_mappings_returned():
    release_compiled_programs_if_crowded(fraction=0.0)
    before = _mappings()
    env = LandingEnv(load("single"), 2, SafetyConfig())
    run_episodes(env, resolve("pretrained:single", env), 2, 0, progress=False)
    grown = _mappings() - before
    assert grown > 300  # a compiled episode program holds hundreds of kernel mappings
    assert not release_compiled_programs_if_crowded(fraction=1.0)  # below the limit: kept
    assert _mappings() - before >= grown * 0.9
    assert release_compiled_programs_if_crowded(fraction=0.0)
    assert _mappings() - before < grown * 0.3

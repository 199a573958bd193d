import numpy as np
import pytest

from sim.env import TabletopEnv


@pytest.fixture(scope="session")
def cup_env():
    env = TabletopEnv("cup")
    yield env
    env.close()


@pytest.fixture(scope="session")
def fork_env():
    env = TabletopEnv("fork")
    yield env
    env.close()


def _run_mode(env, seed: int, modes: list[str], noise: float = 1.0):
    env.reset(seed)
    rng = np.random.default_rng(10_000 + seed)
    return [env.execute(env.task.plan(env, phase, mode, rng, noise), phase)
            for phase, mode in zip(env.task.phases, modes, strict=True)]


@pytest.fixture(scope="session")
def run_mode():
    """run_mode(env, seed, modes, noise=1.0): seeded reset, then one plan of the given mode per phase;
    returns the executed segments."""
    return _run_mode

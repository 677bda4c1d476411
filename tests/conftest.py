import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

import numpy as np
import pytest

import torquewatch as tw


@pytest.fixture(scope="session")
def baxter() -> tw.Robot:
    return tw.load_robot("baxter_left")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20170401)

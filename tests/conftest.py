import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco
# one BLAS/OpenMP thread per process (before numpy is imported; the CLI subprocesses inherit it): `make test`
# runs two workers on two cores, and OpenBLAS's idle threads spin on the core the other worker needs
for _threads in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_threads, "1")

import numpy as np
import pytest

import torquewatch as tw


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(config, items):
    """`--dist loadgroup` (`make test`): pytest-xdist 3.8 groups tests by an "@group" suffix it gives the nodeid
    through ``item._nodeid``; pytest 9 builds the nodeid from ``item._id``, so the suffix was lost and the grouped
    tests (the live-ROS ones, the shared calibrations) ran on both workers, each computing their session
    fixtures. Put the suffix where pytest 9 reads it."""
    if not getattr(config.option, "loadgroup", False):
        return
    from _pytest.nodeid import coerce_node_id

    for item in items:
        names = sorted({str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
                        for mark in item.iter_markers("xdist_group")})
        if names and not item.nodeid.endswith("@" + "_".join(names)):
            item._id = coerce_node_id(f"{item.nodeid}@{'_'.join(names)}")


@pytest.fixture(scope="session")
def baxter() -> tw.Robot:
    return tw.load_robot("baxter_left")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20170401)


class SharedFixtures:
    """Values computed once per test session across pytest-xdist workers: the first worker to ask computes and
    stores (pickle, under a file lock), the others load it. For the expensive simulated runs and calibrations
    that several workers' tests share (a module's tests may run on both workers)."""

    def __init__(self, root) -> None:
        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)

    def get(self, key: str, compute):
        import fcntl
        import pickle

        path = self.root / f"{key}.pkl"
        with open(self.root / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one computes; the others wait for it and load
            if path.exists():
                return pickle.loads(path.read_bytes())
            value = compute()
            partial = path.with_suffix(".partial")
            partial.write_bytes(pickle.dumps(value))
            partial.rename(path)
            return value


@pytest.fixture(scope="session")
def shared_fixtures(tmp_path_factory, request) -> SharedFixtures:
    """Shared across xdist's workers; without xdist (``pytest -p no:xdist``, or no -n) the session's own."""
    worker = getattr(request.config, "workerinput", {}).get("workerid", "master")
    base = tmp_path_factory.getbasetemp()
    return SharedFixtures((base if worker == "master" else base.parent) / "shared-fixtures")


def calibrated_detectors(shared_fixtures: SharedFixtures, key: str, robot, kinds, log_factory) -> dict:
    """Detectors of ``kinds`` calibrated on ``log_factory()``, computed once per session (their configurations are
    what is shared: a detector rebuilt from its configuration decides as the calibrated one, tested)."""
    import json
    import tempfile

    def compute():
        log = log_factory()
        configs = {}
        for kind in kinds:
            detector = tw.make_detector(kind, robot)
            detector.calibrate(log)
            configs[kind] = json.dumps(detector.config())
        return configs

    detectors = {}
    for kind, text in shared_fixtures.get(key, compute).items():
        with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as handle:
            handle.write(text)
        detectors[kind] = tw.load_detector(handle.name, robot)
        os.unlink(handle.name)
    return detectors

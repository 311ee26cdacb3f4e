import os

import numpy as np
import pytest

import cordex_warp  # noqa: F401  (registers Newton's USD schemas first)


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu",
                     help="Warp device the tests run their kernels on (cpu, cuda:0); the same tests run on a GPU")


@pytest.fixture(scope="session")
def device(request) -> str:
    """The Warp device under test (``pytest --device cuda:0``)."""
    from cordex_warp.warp_setup import init_warp

    return init_warp(request.config.getoption("--device"))


@pytest.fixture(scope="session")
def on_cpu(device) -> bool:
    """Byte-for-byte reproducibility is promised on the CPU (GPU atomics may reorder sums)."""
    return device == "cpu"


@pytest.fixture(scope="session", autouse=True)
def _quiet_warp():
    from cordex_warp.warp_setup import init_warp

    init_warp()


@pytest.fixture(scope="session")
def hands():
    from cordex_warp.hands import load_hand

    return {n: load_hand(n) for n in ("shadow", "inspire")}


@pytest.fixture(scope="session")
def exported(tmp_path_factory, hands):
    """Every built-in hand exported once in every format: {(hand, fmt): path}."""
    from cordex_warp.hands import export_hand

    d = tmp_path_factory.mktemp("hands")
    out = {}
    for name, h in hands.items():
        for fmt, ext in (("usd", "usda"), ("urdf", "urdf"), ("mjcf", "xml")):
            p = str(d / f"{name}.{ext}")
            export_hand(h, fmt, p)
            out[(name, fmt)] = p
    return out


def random_grasps(hand, n, rng, spread=0.3):
    from cordex_warp.transforms import quat_normalize

    return rng.normal(size=(n, 3)) * spread, quat_normalize(rng.normal(size=(n, 4))), hand.random_q(n, rng)


@pytest.fixture
def rng(request):
    """A generator seeded from the test's name: every run of a test sees the same numbers."""
    import zlib

    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: small batched ops (IK, the tiny predictor) run 10-20x slower
    with two threads on a loaded 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

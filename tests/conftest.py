"""Shared fixtures: the (backend, device) parametrisation every parity test reuses, the real data, and a torus's
exact depth maps (stereo output without matching errors).

``pytest --device cuda`` (repeatable: ``--device cpu --device cuda``) picks the devices of the accelerated
backends; ``--backends warp`` narrows the backends. A requested backend or device that cannot start *fails* the
test (it never skips silently), so a CUDA run proves CUDA ran.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ibmgpu import backends

from .scenes import unavailable

SHARED_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def pytest_addoption(parser):
    parser.addoption("--device", action="append", default=None, help="device for Warp/Taichi tests (default cpu)")
    parser.addoption("--backends", default="warp,taichi", help="comma-separated accelerated backends to test")


def pytest_generate_tests(metafunc):
    if "backend_device" in metafunc.fixturenames:
        devices = metafunc.config.getoption("--device") or ["cpu"]
        names = [name for name in metafunc.config.getoption("--backends").split(",") if name]
        # device outermost: Taichi switches arch with ti.reset(), so keep the tests of one device together
        params = [(name, device) for device in devices for name in names]
        metafunc.parametrize("backend_device", params, ids=[f"{b}-{d}" for b, d in params], indirect=True)


def pytest_collection_modifyitems(items):
    """Group parity tests by device so that Taichi changes arch once per device, not once per test."""

    def device_of(item):
        callspec = getattr(item, "callspec", None)
        if callspec is None or "backend_device" not in callspec.params:
            return ""
        return callspec.params["backend_device"][1]

    items.sort(key=device_of)


@pytest.fixture
def backend_device(request) -> tuple[str, str]:
    """(backend, device) for an accelerated backend, started; fails when it cannot start."""
    backend, device = request.param
    try:
        backends.start_backend(backend, device)
    except backends.BackendUnavailableError as error:
        pytest.fail(f"{backend} on {device} was requested but cannot start: {error}")
    return backend, device


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data``; missing data fails under CI (``CI=true``) and skips elsewhere."""
    if not SHARED_DATA.is_dir():
        unavailable(f"real data folder {SHARED_DATA} is missing (clone ../shared beside the repository)")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def torus_maps():
    """A torus seen by two rings of 12 views (above and below), its exact rendered depth maps as stereo output."""
    from ibmgpu.stereo import DepthMap
    from ibmgpu.synthetic import Torus, render, ring_cameras

    torus = Torus(major_radius=0.34, minor_radius=0.13)
    cameras = ring_cameras(12, elevation_deg=40, width=96, height=72) + ring_cameras(
        12, elevation_deg=-40, width=96, height=72, start_deg=15
    )
    views = render(torus, cameras)
    maps = []
    for view, camera in enumerate(cameras):
        depth = np.where(views.masks[view], views.depths[view], np.nan).astype(np.float32)
        planes = np.linspace(np.nanmin(depth), np.nanmax(depth), 64)
        maps.append(DepthMap(depth, np.zeros_like(depth), np.ones_like(depth), planes, view, camera))
    return torus, maps, views.images

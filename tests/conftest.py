"""Test tiers (markers), the import path of the shared helpers (tests/support/), a private state folder, and the
in-process vehicle fixtures of the MAVLink protocol tests.

* ``slow``: an in-process flight or a statistics run that takes a second or more;
* ``process``: starts programs (the SITL, the ground station, a flooder) as child processes;
* ``client``: flies with a third-party client (MAVSDK-Python, MAVProxy); implies ``process``.

The unit tier is ``python -m pytest -m "not slow and not process"`` (under a minute on two
cores); plain ``python -m pytest`` runs everything, as CI does.
"""

from __future__ import annotations

import os

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: an in-process flight or statistics run of a second or more")
    config.addinivalue_line("markers", "process: starts programs (SITL, ground station) as child processes")
    config.addinivalue_line("markers", "client: flies with a third-party client (MAVSDK-Python, MAVProxy)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A ``client`` test starts programs too: it is in the ``process`` tier whatever its module says."""
    for item in items:
        if item.get_closest_marker("client") is not None and item.get_closest_marker("process") is None:
            item.add_marker(pytest.mark.process)


@pytest.fixture(autouse=True, scope="session")
def _private_state_folder(tmp_path_factory):
    """The programs keep the GCS signing key in the user's state folder: the tests get one of their own.

    Set for the whole session (the programs the tests start inherit it), so a key provisioned by
    a test, or by the user's own runs, never decides whether another test's GCS link signs.
    """
    before = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if before is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = before


@pytest.fixture
def vehicle():
    """An in-process vehicle with its ground-station service on loopback UDP (tests/support/gcs_harness.py)."""
    from support.gcs_harness import make_vehicle

    v = make_vehicle()
    try:
        yield v
    finally:
        v.close()


@pytest.fixture
def flying(vehicle):
    """The same vehicle, armed and hovering 1.5 m up."""
    vehicle.arm_and_take_off(1.5)
    return vehicle

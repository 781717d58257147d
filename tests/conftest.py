"""Test tiers (markers) and the import path of the shared helpers (tests/support/).

* ``slow``: an in-process flight or a statistics run that takes a second or more;
* ``process``: starts programs (the SITL, the ground station, a flooder) as child processes;
* ``client``: flies with a third-party client (MAVSDK-Python, MAVProxy); implies ``process``.

The unit tier is ``python -m pytest -m "not slow and not process"`` (under a minute on two
cores); plain ``python -m pytest`` runs everything, as CI does.
"""

from __future__ import annotations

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

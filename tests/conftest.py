"""Test-wide settings: the ``cluster`` marker for tests that start real processes talking
over Zenoh (minutes each). ``pytest -m "not cluster"`` is the quick loop; CI runs all."""

import pytest

CLUSTER_MODULES = {"test_cluster", "test_recovery", "test_hostile", "test_secure", "test_netns"}


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "cluster: starts a Zenoh cluster of real OS processes (slow)"
    )


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in CLUSTER_MODULES:
            item.add_marker(pytest.mark.cluster)


def pytest_terminal_summary(terminalreporter):
    from tests.podman_util import REPORT

    if REPORT:
        terminalreporter.section("container engine")
        for line in REPORT:
            terminalreporter.write_line(line)

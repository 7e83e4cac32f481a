"""Test-wide settings: the ``cluster`` marker for tests that start real processes talking
over Zenoh (minutes each). ``pytest -m "not cluster"`` is the quick loop; CI runs all."""

import pytest

from tests.cluster_util import SMALL_RUN

CLUSTER_MODULES = {"test_cluster", "test_recovery", "test_hostile", "test_secure", "test_netns"}


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "cluster: starts a Zenoh cluster of real OS processes (slow)"
    )


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in CLUSTER_MODULES:
            item.add_marker(pytest.mark.cluster)


@pytest.fixture(autouse=True)
def _no_zenoh_outside_cluster_tests(request, monkeypatch):
    """A test not marked ``cluster`` that opens a Zenoh session fails, naming the marker, so
    that ``-m "not cluster"`` really starts none (in this process; a CLI test's children
    are its own)."""
    if request.node.get_closest_marker("cluster") is not None:
        return
    import zenoh

    def refuse(*args, **kwargs):
        raise AssertionError(
            f"{request.node.nodeid} opens a Zenoh session: mark it @pytest.mark.cluster"
        )

    monkeypatch.setattr(zenoh, "open", refuse)


@pytest.fixture
def small_run():
    """The tests' small in-process run (``SMALL_RUN``, three iterations) as a builder:
    ``small_run(**overrides)`` is ``load_config`` with them on top."""
    from coordinator.config import load_config

    def build(**over):
        return load_config(None, {"transport": "inproc", **SMALL_RUN, "steps": 3 * 800, **over})

    return build


def pytest_terminal_summary(terminalreporter):
    from tests.podman_util import REPORT

    if REPORT:
        terminalreporter.section("container engine")
        for line in REPORT:
            terminalreporter.write_line(line)

"""Fixtures and hooks for the tests; the helpers they use are in tests/helpers.py."""

from __future__ import annotations

import pytest

from tests.helpers import Procs, swarm_name


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("swarm")
    group.addoption(
        "--fuzz-messages",
        type=int,
        default=10_000,
        help="messages tests/test_fuzz.py sends to the running swarm (default: %(default)s)",
    )
    group.addoption(
        "--fuzz-seed", type=int, default=1, help="seed of the fuzz messages (default: %(default)s)"
    )
    group.addoption(
        "--fuzz-mode",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="clock of the swarm tests/test_fuzz.py fuzzes (default: %(default)s)",
    )


@pytest.fixture
def fuzz_messages(request) -> int:
    return request.config.getoption("--fuzz-messages")


@pytest.fixture
def fuzz_seed(request) -> int:
    return request.config.getoption("--fuzz-seed")


@pytest.fixture
def fuzz_mode(request) -> str:
    return request.config.getoption("--fuzz-mode")


@pytest.fixture
def procs(request):
    """A swarm name of the test's own, and the processes it starts, none of which may outlive it."""
    p = Procs(swarm_name())
    yield p
    left = p.cleanup()
    if request.node.rep_call.passed if hasattr(request.node, "rep_call") else True:
        assert left == [], f"processes left running after the test: {left}"


@pytest.fixture(scope="module")
def module_procs():
    """`procs` for a module-scoped fixture: one swarm run that a module's tests share."""
    p = Procs(swarm_name())
    yield p
    left = p.cleanup()
    assert left == [], f"processes left running after the module: {left}"


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    if rep.when == "call":
        item.rep_call = rep
    return rep

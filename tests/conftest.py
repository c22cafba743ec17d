"""Shared pytest configuration.

``--slow`` runs the tests marked ``@pytest.mark.slow`` (long physics statistics, end-to-end
runs); without it they are reported as skipped, with the reason, so the default suite stays
fast and a reader sees what was left out. The marker itself is declared in pyproject.toml.
"""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--slow", action="store_true", default=False,
                     help="also run tests marked @pytest.mark.slow (long physics statistics)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--slow"):
        return
    skip_slow = pytest.mark.skip(reason="slow test: run with --slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)

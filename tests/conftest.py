"""Fixtures shared across the test files: the demo policy, a NumPy imitation fit cached in
pytest's cache (:mod:`demo_support`, which also holds the small mission the twin tests fly)."""

import demo_support
import pytest


@pytest.fixture(scope="session")
def demo_policy_path(request, tmp_path_factory) -> str:
    """The imitation demo policy's file (fitted once, then read from pytest's cache)."""
    return demo_support.demo_policy_path(request, tmp_path_factory)


@pytest.fixture(scope="session")
def demo_policy(demo_policy_path):
    """The imitation demo policy, loaded."""
    from jaxrov.export import NumpyPolicy

    return NumpyPolicy.load(demo_policy_path)

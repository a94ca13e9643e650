"""The docstring examples of the barrier, HOCBF, class-K and scenario modules run as written."""

from __future__ import annotations

import doctest
import importlib

import pytest


@pytest.mark.parametrize(
    "name", ["safefilter.barriers", "safefilter.hocbf", "safefilter.scenario", "safefilter.class_k"]
)
def test_docstring_examples(name: str) -> None:
    result = doctest.testmod(
        importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE
    )
    assert result.failed == 0
    assert result.attempted > 0

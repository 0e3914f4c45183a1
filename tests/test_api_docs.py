"""The public API's docstrings: every name ``visplan`` exports says its arguments (Google style,
``Args:`` naming exactly the parameters it takes), what a function returns, and shows an
example; every example in their modules runs and prints what its docstring says."""

from __future__ import annotations

import doctest
import importlib
import inspect
import re

import pytest

import visplan

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
_ENTRY = re.compile(r"^    (\*{0,2}\w+)(?: \(.*\))?:")


def _api_modules() -> list[str]:
    """The modules that define the names ``visplan`` exports (``visplan.simulate`` the module,
    not the function the package exports under that name)."""
    return sorted({getattr(visplan, name).__module__ for name in visplan.__all__})


def _examples() -> list[doctest.DocTest]:
    finder = doctest.DocTestFinder()
    return [test for name in _api_modules() for test in finder.find(importlib.import_module(name)) if test.examples]


def _documented_args(doc: str) -> list[str] | None:
    """The names under ``Args:`` in a docstring (``None`` without that section)."""
    lines = doc.splitlines()
    if "Args:" not in lines:
        return None
    names = []
    for line in lines[lines.index("Args:") + 1:]:
        if line and not line.startswith(" "):
            break
        entry = _ENTRY.match(line)
        if entry:
            names.append(entry.group(1))
    return names


def _parameters(obj) -> list[str]:
    stars = {inspect.Parameter.VAR_POSITIONAL: "*", inspect.Parameter.VAR_KEYWORD: "**"}
    return [stars.get(p.kind, "") + p.name for p in inspect.signature(obj).parameters.values() if p.name != "self"]


@pytest.mark.parametrize("example", _examples(), ids=lambda test: test.name)
def test_each_example_prints_what_its_docstring_says(example: doctest.DocTest) -> None:
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    runner.run(example, out=report.append)
    assert runner.failures == 0, "".join(report)


@pytest.mark.parametrize("name", visplan.__all__)
def test_every_exported_name_says_its_arguments_and_returns_and_shows_an_example(name: str) -> None:
    obj = getattr(visplan, name)
    doc = inspect.getdoc(obj)
    assert doc, f"visplan.{name} has no docstring"
    if _parameters(obj):
        assert _documented_args(doc) == _parameters(obj), f"visplan.{name}: Args: should name {_parameters(obj)}"
    if not inspect.isclass(obj):
        assert "\nReturns:\n" in doc, f"visplan.{name} says nothing under Returns:"
    assert "\nExamples:\n" in doc and doctest.DocTestParser().get_examples(doc), f"visplan.{name} shows no example"


@pytest.mark.parametrize("name", [name for name in visplan.__all__ if inspect.isclass(getattr(visplan, name))])
def test_the_methods_of_exported_classes_that_list_arguments_list_them_all(name: str) -> None:
    for attribute, method in vars(getattr(visplan, name)).items():
        doc = inspect.getdoc(method) if inspect.isfunction(method) or isinstance(method, classmethod) else None
        documented = _documented_args(doc) if doc else None
        if documented is not None:
            function = method.__func__ if isinstance(method, classmethod) else method
            parameters = [p for p in _parameters(function) if p != "cls"]
            assert documented == parameters, f"visplan.{name}.{attribute}: Args: should name {parameters}"

"""No ``Any`` in the public signatures of the runtime and the stages (issue 21, item 5).

Every public function, class (its constructor) and public method of the modules of
:mod:`exocli.runtime`, and the stage functions of :mod:`exocli.pipeline` and
:mod:`exocli.cohort`, has its annotations resolved with :func:`typing.get_type_hints`;
``typing.Any`` anywhere in a parameter or return annotation (nested too:
``dict[str, Any]``, the members of a TypedDict returned) fails the test.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import sys
import typing
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

RUNTIME_MODULES = ("config", "controller", "planner", "protocol", "reference", "service",
                   "types")
#: the functions behind the CLI's stages (what ``exo <stage>`` calls) and the cohort study's
#: public functions
STAGES = {
    "exocli.pipeline": ("import_csv", "import_mcap", "write_imported", "inspect_file",
                        "record_demonstrations", "fit_promp_stage", "update_promp_stage",
                        "train_grader_stage", "grade_stage", "identify_friction_stage",
                        "run_session_stage"),
    "exocli.cohort": ("cell_rows", "summary_markdown", "plot_study"),
}


def _any_in(tp: object, seen: set[int] | None = None) -> bool:
    """Whether ``typing.Any`` occurs in the annotation ``tp`` (recursing into generics,
    unions and the fields of TypedDicts and of the dataclasses a stage returns)."""
    seen = set() if seen is None else seen
    if tp is typing.Any:
        return True
    if id(tp) in seen:
        return False
    seen.add(id(tp))
    if typing.is_typeddict(tp):
        return any(_any_in(t, seen) for t in typing.get_type_hints(tp).values())
    if typing.get_origin(tp) is np.ndarray:
        return False  # numpy's own shape parameter (NDArray[np.float64]) is not ours
    return any(_any_in(a, seen) for a in typing.get_args(tp))


def _signatures(obj: object, qual: str) -> Iterator[tuple[str, Callable[..., object]]]:
    if inspect.isclass(obj):
        if obj.__init__ is not object.__init__:
            yield f"{qual}.__init__", obj.__init__
        for name, member in vars(obj).items():
            if name.startswith("_"):
                continue
            fn = member.__func__ if isinstance(member, (classmethod, staticmethod)) else member
            if isinstance(fn, property):
                fn = fn.fget
            if inspect.isfunction(fn):
                yield f"{qual}.{name}", fn
    elif inspect.isfunction(obj):
        yield qual, obj


def _public(module_name: str) -> Iterator[tuple[str, Callable[..., object]]]:
    mod = importlib.import_module(module_name)
    names = getattr(mod, "__all__", None) or [n for n in vars(mod) if not n.startswith("_")]
    for name in names:
        obj = getattr(mod, name)
        if getattr(obj, "__module__", None) != module_name:
            continue  # imported from elsewhere: checked where it is defined
        yield from _signatures(obj, f"{module_name}.{name}")


def _type_checking_names(fn: Callable[..., object]) -> dict[str, object]:
    """The names a module imports under ``if TYPE_CHECKING:`` (annotations may use them)."""
    mod = sys.modules.get(getattr(fn, "__module__", ""), None)
    if mod is None or getattr(mod, "__file__", None) is None:
        return {}
    names: dict[str, object] = {}
    for node in ast.walk(ast.parse(Path(mod.__file__).read_text())):
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING",
                                                                   "typing.TYPE_CHECKING"):
            exec(compile(ast.Module(body=node.body, type_ignores=[]), mod.__file__, "exec"),
                 vars(mod).copy(), names)
    return names


def _hints(fn: Callable[..., object]) -> dict[str, object]:
    return typing.get_type_hints(fn, localns=_type_checking_names(fn))


def _offenders(items: Iterator[tuple[str, Callable[..., object]]]) -> list[str]:
    bad = []
    for qual, fn in items:
        hints = _hints(fn)
        bad += [f"{qual}: {k} = {t}" for k, t in hints.items() if _any_in(t)]
    return bad


def _runtime() -> Iterator[tuple[str, Callable[..., object]]]:
    for m in RUNTIME_MODULES:
        yield from _public(f"exocli.runtime.{m}")


def _stages() -> Iterator[tuple[str, Callable[..., object]]]:
    for module_name, names in STAGES.items():
        mod = importlib.import_module(module_name)
        for name in names:
            yield f"{module_name}.{name}", getattr(mod, name)


def _returned_dataclasses() -> Iterator[tuple[str, Callable[..., object]]]:
    """The constructors of the dataclasses the stages return (their fields)."""
    for qual, fn in _stages():
        ret = _hints(fn).get("return")
        if dataclasses.is_dataclass(ret):
            yield f"{qual} -> {ret.__name__}", ret.__init__


class _WithAny(typing.TypedDict):
    x: int
    y: list[typing.Any]


def test_the_check_finds_any():
    def f(a: dict[str, typing.Any], b: int) -> list[tuple[int, typing.Any]]: ...

    def g(a: int | None) -> dict[str, list[float]] | NDArray[np.float64]: ...

    def h() -> _WithAny: ...

    assert _offenders(iter([("f", f)])) == [
        "f: a = dict[str, typing.Any]", "f: return = list[tuple[int, typing.Any]]"]
    assert _offenders(iter([("g", g)])) == []
    assert len(_offenders(iter([("h", h)]))) == 1


@pytest.mark.parametrize("source", [_runtime, _stages, _returned_dataclasses],
                         ids=["runtime", "stages", "stage-results"])
def test_no_any_in_public_signatures(source):
    items = list(source())
    assert len(items) > 3  # the walk found the functions
    assert _offenders(iter(items)) == []

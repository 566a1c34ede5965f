"""Every public function's, method's and class's parameters are documented (numpydoc).

As python-control does: each parameter of a public callable defined in a softtwin module
(``__module__`` is that module, the name has no leading ``_``) must be named in its docstring's
``Parameters`` section (or ``Other Parameters``). A class is checked through its own ``__init__``
(or ``__new__``), documented in the class docstring's ``Parameters``; a dataclass's or
NamedTuple's parameters are its fields and may be in ``Attributes``. ``self``/``cls``, ``*args``
and ``**kwargs`` are exempt, and so are properties and methods with no parameters but ``self``.
The numpydoc is parsed by hand (no numpydoc dependency): a section is a header line followed by
a line of dashes; its entries are the lines at the header's indentation, ``name : type`` or
``name1, name2 : type``.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import inspect
import pkgutil
import re
import typing
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

import pytest

import softtwin

# Modules that import rclpy (ROS 2): checked only where ROS is installed.
ROS_MODULES = {"softtwin.ros2.node", "softtwin.ros2_cli"}

FUNCTION_SECTIONS = ("Parameters", "Other Parameters")
FIELD_SECTIONS = ("Parameters", "Other Parameters", "Attributes")

_ENTRY = re.compile(r"^\**\w+(\s*,\s*\**\w+)*\s*(:.*)?$")


def numpydoc_names(doc: str | None, sections: tuple[str, ...]) -> set[str]:
    """The parameter names a numpydoc docstring's sections list.

    Parameters
    ----------
    doc : str or None
        the docstring (raw or cleaned; ``None``: no names).
    sections : tuple of str
        section headers to read, e.g. ``("Parameters",)``.

    Returns
    -------
    set of str
        the names of the entries (leading ``*`` stripped), ``name1, name2 : type`` giving both.
    """
    if not doc:
        return set()
    lines = inspect.cleandoc(doc).splitlines()
    names: set[str] = set()
    i = 0
    while i < len(lines) - 1:
        header, dashes = lines[i], lines[i + 1]
        if not _is_header(header, dashes):
            i += 1
            continue
        indent = _indent(header)
        i += 2
        while i < len(lines):
            line = lines[i]
            if i + 1 < len(lines) and _is_header(line, lines[i + 1]):
                break  # the next section
            if line.strip() and _indent(line) < indent:
                break  # dedented: the section (of a nested block) ended
            if header.strip() in sections and line.strip() and _indent(line) == indent:
                entry = line.strip()
                if _ENTRY.match(entry):
                    head = entry.split(":", 1)[0]
                    names.update(n.strip().lstrip("*") for n in head.split(","))
            i += 1
    return names


def _is_header(line: str, next_line: str) -> bool:
    under = next_line.strip()
    return bool(line.strip()) and len(under) >= 3 and set(under) == {"-"} and _indent(line) == _indent(next_line)


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def softtwin_modules() -> Iterator[ModuleType]:
    """Every importable module of the softtwin package (ROS modules only where rclpy imports).

    Yields
    ------
    module
        the imported module; a module other than a ROS one that fails to import raises.
    """
    yield softtwin
    infos = pkgutil.walk_packages(softtwin.__path__, "softtwin.", onerror=lambda name: None)
    for info in sorted(infos, key=lambda m: m.name):
        if info.name in ROS_MODULES:
            try:
                yield importlib.import_module(info.name)
            except ImportError:
                continue
        else:
            yield importlib.import_module(info.name)


def _params(func: Callable[..., Any], bound: bool) -> list[str]:
    """The names of a callable's parameters that need documenting.

    Parameters
    ----------
    func : callable
        the function (unbound, as defined).
    bound : bool
        whether its first parameter is ``self``/``cls`` (exempt).
    """
    try:
        sig = inspect.signature(func)
    except (TypeError, ValueError):
        return []
    params = list(sig.parameters.values())
    if bound and params:
        params = params[1:]
    skip = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return [p.name for p in params if p.kind not in skip]


def _missing(params: list[str], doc: str | None, sections: tuple[str, ...]) -> list[str]:
    documented = numpydoc_names(doc, sections)
    return [p for p in params if p not in documented]


def _is_record(cls: type) -> bool:
    """Whether a class's parameters are its fields (a dataclass or a NamedTuple)."""
    return dataclasses.is_dataclass(cls) or (issubclass(cls, tuple) and hasattr(cls, "_fields"))


def _class_offenders(cls: type) -> Iterator[tuple[str, list[str]]]:
    """(qualified name, undocumented parameters) of a class and of its public methods."""
    if not (issubclass(cls, enum.Enum) or typing.is_typeddict(cls) or getattr(cls, "_is_protocol", False)):
        ctor = vars(cls).get("__init__") or vars(cls).get("__new__")
        if isinstance(ctor, staticmethod):  # __new__
            ctor = ctor.__func__
        if inspect.isfunction(ctor):
            sections = FIELD_SECTIONS if _is_record(cls) else FUNCTION_SECTIONS
            missing = _missing(_params(ctor, bound=True), inspect.getdoc(cls), sections)
            if missing:
                yield cls.__qualname__, missing
    for name, attr in vars(cls).items():
        if name.startswith("_"):
            continue
        if isinstance(attr, staticmethod):
            func, bound = attr.__func__, False
        elif isinstance(attr, classmethod):
            func, bound = attr.__func__, True
        elif inspect.isfunction(attr):
            func, bound = attr, True
        else:
            continue  # properties, attributes, nested classes
        missing = _missing(_params(func, bound), inspect.getdoc(func), FUNCTION_SECTIONS)
        if missing:
            yield f"{cls.__qualname__}.{name}", missing


def offenders() -> list[str]:
    """One line per public callable with undocumented parameters: module, name, parameters."""
    out = []
    for module in softtwin_modules():
        for name, obj in sorted(vars(module).items()):
            if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
                continue
            found: list[tuple[str, list[str]]] = []
            if inspect.isclass(obj):
                found.extend(_class_offenders(obj))
            elif inspect.isfunction(obj):
                missing = _missing(_params(obj, bound=False), inspect.getdoc(obj), FUNCTION_SECTIONS)
                if missing:
                    found.append((obj.__qualname__, missing))
            out.extend(f"{module.__name__}: {qualname}: {', '.join(missing)}" for qualname, missing in found)
    return out


def test_numpydoc_parser() -> None:
    doc = """Summary.

    Parameters
    ----------
    a : float [m]
        first.
    b, *c : int
        Not a parameter line: : stays a description.
    d
        no type.

    Returns
    -------
    e : float
        not a parameter.
    """
    assert numpydoc_names(doc, FUNCTION_SECTIONS) == {"a", "b", "c", "d"}
    assert numpydoc_names(doc, ("Returns",)) == {"e"}
    assert numpydoc_names(None, FUNCTION_SECTIONS) == set()


def test_every_public_parameter_is_documented() -> None:
    found = offenders()
    if found:
        pytest.fail(f"{len(found)} public callables with undocumented parameters:\n" + "\n".join(found), pytrace=False)

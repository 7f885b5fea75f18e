"""The methods keto knows, in one registry that the CLI, evaluation, collection, the
self-supervised loop, the benchmark, rendering and the report all read.

>>> from keto.methods import get_method, method_names
>>> method_names()[:4]
('noop', 'random', 'heuristic', 'oracle')
>>> get_method("keto").label
'KETO'

A method is a :class:`~keto.methods.base.Method`: a name, a label and a colour, whether it learns
from trials, its policy, and for a learned one how it fits and when a fit is current.

**Adding a method to keto**: one file ``keto/methods/NAME.py`` with a ``Method`` subclass, and
one line in :data:`BUILTIN`.

**Plug-ins** (a method that lives outside keto) are found in two places, both read whenever the
registry is read, in every process: keto runs episodes in ``spawn`` worker processes, which
start with a fresh interpreter, so a method registered only in the parent's memory would be
unknown to them; both sources below reach the workers.

* Entry points in group ``keto.methods`` of an installed distribution, e.g. in its
  ``pyproject.toml``::

      [project.entry-points."keto.methods"]
      mine = "my_package.methods:Mine"

* The environment variable ``KETO_METHODS``: comma-separated ``module:attr`` entries, e.g.
  ``KETO_METHODS=my_methods:Mine,my_methods:Other``. The module must be importable in every
  process (installed, or its folder on ``PYTHONPATH``); workers inherit the environment.

``attr`` names a ``Method`` subclass (made with no arguments) or a ``Method`` instance. A
plug-in's name must be new: a plug-in cannot replace a built-in method or another plug-in. A
plug-in that cannot be loaded is a one-line :class:`~keto.errors.KetoError` naming it.

Importing this package imports no torch and no simulator: methods import their policies and
trainers when asked for them.
"""

from __future__ import annotations

import importlib
import os
from functools import cache
from typing import TYPE_CHECKING

from keto.errors import KetoError
from keto.methods.base import Budget, Method

if TYPE_CHECKING:
    from keto.policies.base import Policy

#: the built-in methods as ``module:class``, in the order keto lists them (loaded like plug-ins,
#: so a new method is its file plus one line here)
BUILTIN: tuple[str, ...] = (
    "keto.methods.noop:Noop",
    "keto.methods.random:Random",
    "keto.methods.heuristic:Heuristic",
    "keto.methods.oracle:Oracle",
    "keto.methods.keto:Keto",
    "keto.methods.template:Template",
    "keto.methods.end_to_end:EndToEnd",
    "keto.methods.end_to_end_raw:EndToEndRaw",
)

#: the entry-point group plug-in distributions register methods in
ENTRY_POINT_GROUP = "keto.methods"
#: the environment variable listing plug-in methods as module:attr entries
ENV_VAR = "KETO_METHODS"


def methods() -> tuple[Method, ...]:
    """Every known method: the built-ins, then entry-point plug-ins (by name), then those of
    ``KETO_METHODS`` (in its order)."""
    found = list(_builtin_methods())
    taken = {m.name: "keto" for m in found}
    for origin, method in _entry_point_methods() + _env_methods(os.environ.get(ENV_VAR, "")):
        if method.name in taken:
            raise KetoError(f"plug-in method {method.name!r} from {origin} clashes with the method of that name "
                            f"from {taken[method.name]}; rename it")
        taken[method.name] = origin
        found.append(method)
    return tuple(found)


def method_names() -> tuple[str, ...]:
    """The names of :func:`methods`, in the same order."""
    return tuple(m.name for m in methods())


def get_method(name: str) -> Method:
    """The method called ``name``, or a one-line KetoError listing the known ones."""
    known = methods()
    for method in known:
        if method.name == name:
            return method
    raise KetoError(f"unknown method {name!r} (known: {', '.join(m.name for m in known)})")


def make_policy(name: str, task: str, checkpoint: str | None = None, explore: float = 0.0) -> Policy:
    """The policy of method ``name`` for ``task`` (:meth:`Method.policy`): learned methods load
    ``checkpoint`` (default: the task's shipped model, where one ships)."""
    return get_method(name).policy(task, checkpoint, explore)


def _check(method: object, origin: str) -> Method:
    """A loaded plug-in as a Method instance, or a one-line KetoError saying what is wrong."""
    if isinstance(method, type) and issubclass(method, Method):
        try:
            method = method()
        except Exception as err:
            raise KetoError(f"plug-in method {origin}: cannot make one ({type(err).__name__}: {err})") from None
    if not isinstance(method, Method):
        raise KetoError(f"plug-in method {origin} is a {type(method).__name__}, not a keto.methods.base.Method "
                        "subclass or instance")
    name = method.name
    if not isinstance(name, str) or not name or any(c in name for c in ", \t\n"):
        raise KetoError(f"plug-in method {origin} has name {name!r}; a name is a non-empty word without commas "
                        "or spaces")
    if not isinstance(method.label, str) or not method.label:
        raise KetoError(f"plug-in method {origin} ({name}) has no label")
    return method


def _load(spec: str, origin: str) -> Method:
    module_name, _, attr = spec.partition(":")
    module_name, attr = module_name.strip(), attr.strip()
    if not module_name or not attr:
        raise KetoError(f"plug-in method {origin}: {spec!r} is not module:attr")
    try:
        module = importlib.import_module(module_name)
    except Exception as err:
        raise KetoError(f"plug-in method {origin}: cannot import {module_name} "
                        f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})") from None
    value = module
    for part in attr.split("."):
        if not hasattr(value, part):
            raise KetoError(f"plug-in method {origin}: {module_name} has no {attr}")
        value = getattr(value, part)
    return _check(value, origin)


@cache
def _builtin_methods() -> tuple[Method, ...]:
    return tuple(_load(spec, f"built-in {spec}") for spec in BUILTIN)


@cache
def _entry_point_methods() -> tuple[tuple[str, Method], ...]:
    # installed distributions do not change while a process runs: read them once
    from importlib.metadata import entry_points

    found = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)
    return tuple((f"entry point {ep.name!r}", _load(ep.value, f"entry point {ep.name!r} ({ep.value})"))
                 for ep in found)


@cache
def _env_methods(value: str) -> tuple[tuple[str, Method], ...]:
    # keyed by the variable's value, so a changed environment is seen at the next read
    entries = [e.strip() for e in value.split(",") if e.strip()]
    return tuple((f"{ENV_VAR} entry {e!r}", _load(e, f"{ENV_VAR} entry {e!r}")) for e in entries)


__all__ = ["BUILTIN", "Budget", "ENTRY_POINT_GROUP", "ENV_VAR", "Method", "get_method", "make_policy", "method_names",
           "methods"]

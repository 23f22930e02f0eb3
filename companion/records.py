"""Slotted dataclasses that compile one method when their class is created, not five or six.

Python's ``dataclass`` (before 3.13) compiles each method it generates from source as the class
is created: ``__init__``, ``__repr__``, ``__eq__``, a frozen class's ``__hash__``,
``__setattr__`` and ``__delattr__``.  That took 1.4 ms a class on the benchmark machine, and the
service's start-up path creates ~80 of them (the config, the SI messages, the counters): 105–120
ms of the ~250 ms that ``companion run`` spends in its own modules before the first sample.

``record`` (frozen) and ``mutable_record`` are those same dataclasses.  The standard
``dataclass`` still lays out the fields, the slots and ``__match_args__``, so ``fields``,
``replace``, ``asdict`` and pattern matching see an ordinary dataclass; only ``__init__`` (every
instance's path) is generated for the class.  Representation, equality, hashing, immutability and
pickling are functions shared by every record class, set on it, that read the class's field
names; their results are the generated methods' (tests/test_records.py holds the two side by side):

* ``repr``: ``Name(a=1, b=2)`` over the fields with ``repr=True`` (``...`` for a record met again
  inside its own repr);
* ``==``: only between instances of the same class, the tuples of the fields with
  ``compare=True``; a frozen record hashes that tuple, a mutable one is unhashable;
* a frozen record refuses assignment and deletion (``FrozenInstanceError``), and pickles and
  copies through ``__getstate__``/``__setstate__`` like a frozen slotted dataclass.

What it does not do: the decorators take no parameters (no ``order``, ``unsafe_hash`` or
``weakref_slot``), and they refuse ``InitVar``, ``kw_only`` and ``init=False`` fields and
inheriting from another dataclass.  The dataclass parameters recorded on
the class (``__dataclass_params__``) are those it was laid out with (no generated repr, eq or
immutability), not the behaviour above.
"""

from __future__ import annotations

import dataclasses
import operator
import reprlib
from collections.abc import Callable
from dataclasses import MISSING, Field, FrozenInstanceError
from typing import Any, TypeVar, dataclass_transform

T = TypeVar("T")

__all__ = ["FrozenInstanceError", "mutable_record", "record"]


def _key(names: tuple[str, ...]) -> Callable[[Any], tuple[Any, ...]]:
    """obj -> the tuple of its attributes `names` (what the generated methods compare and hash)."""
    if len(names) >= 2:
        return operator.attrgetter(*names)
    if names:
        name = names[0]
        return lambda obj: (getattr(obj, name),)
    return lambda obj: ()


# The shared methods (set on each record class; they read its field names from class attributes).

@reprlib.recursive_repr()
def _repr(self: Any) -> str:
    cls = type(self)
    parts = [f"{name}={getattr(self, name)!r}" for name in cls._record_repr_names]
    return f"{cls.__qualname__}({', '.join(parts)})"


def _eq(self: Any, other: Any) -> Any:
    if other.__class__ is self.__class__:
        key = self._record_compare_key
        return key(self) == key(other)
    return NotImplemented


def _hash(self: Any) -> int:
    return hash(self._record_hash_key(self))


def _frozen_setattr(self: Any, name: str, value: Any) -> None:
    cls = type(self)
    if cls is cls._record_class or name in cls.__dataclass_fields__:
        raise FrozenInstanceError(f"cannot assign to field {name!r}")
    super(cls._record_class, self).__setattr__(name, value)


def _frozen_delattr(self: Any, name: str) -> None:
    cls = type(self)
    if cls is cls._record_class or name in cls.__dataclass_fields__:
        raise FrozenInstanceError(f"cannot delete field {name!r}")
    super(cls._record_class, self).__delattr__(name)


def _getstate(self: Any) -> list[Any]:
    return [getattr(self, f.name) for f in dataclasses.fields(self)]


def _setstate(self: Any, state: list[Any]) -> None:
    for f, value in zip(dataclasses.fields(self), state, strict=True):
        object.__setattr__(self, f.name, value)


class _FactoryMarker:
    __slots__ = ()

    def __repr__(self) -> str:
        return "<factory>"


_FACTORY = _FactoryMarker()


def _init_fn(cls: type, fields: tuple[Field[Any], ...], frozen: bool) -> Callable[..., None]:
    """The class's ``__init__``, compiled from source as dataclass does (one exec)."""
    params: list[str] = []
    body: list[str] = []
    env: dict[str, Any] = {"__object_setattr": object.__setattr__, "__factory_marker": _FACTORY}
    for f in fields:
        name = f.name
        value = name
        if f.default is not MISSING:
            env[f"__default_{name}"] = f.default
            params.append(f"{name}=__default_{name}")
        elif f.default_factory is not MISSING:
            env[f"__factory_{name}"] = f.default_factory
            params.append(f"{name}=__factory_marker")
            value = f"(__factory_{name}() if {name} is __factory_marker else {name})"
        else:
            params.append(name)
        body.append(f"  __object_setattr(self, {name!r}, {value})" if frozen else f"  self.{name} = {value}")
    if hasattr(cls, "__post_init__"):
        body.append("  self.__post_init__()")
    src = (f"def __create__({', '.join(env)}):\n"
           f" def __init__(self{''.join(', ' + p for p in params)}):\n"
           + ("\n".join(" " + line for line in body) if body else "  pass")
           + "\n return __init__\n")
    ns: dict[str, Any] = {}
    exec(src, {}, ns)  # the text is built from the class's own field names only
    init: Callable[..., None] = ns["__create__"](**env)
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__annotations__ = {**{f.name: f.type for f in fields}, "return": None}  # as dataclass's
    init.__module__ = cls.__module__
    return init


_REFUSED_FROZEN = ("__setattr__", "__delattr__")


def _build(cls: type[T], *, frozen: bool) -> type[T]:
    own = cls.__dict__
    if any(dataclasses.is_dataclass(b) for b in cls.__mro__):
        raise TypeError(f"{cls.__name__}: a record cannot be, or inherit from, a dataclass")
    if frozen:
        for name in _REFUSED_FROZEN:
            if name in own:
                raise TypeError(f"Cannot overwrite attribute {name} in class {cls.__name__}")
    doc = cls.__doc__
    if not doc:
        cls.__doc__ = "-"  # dataclass would describe it by inspect.signature: set below instead
    laid: Any = dataclasses.dataclass(cls, init=False, repr=False, eq=False, frozen=False, slots=True)
    all_fields = laid.__dataclass_fields__.values()
    if any(f._field_type is dataclasses._FIELD_INITVAR for f in all_fields):  # type: ignore[attr-defined]
        raise TypeError(f"{cls.__name__}: InitVar fields are not supported")
    fields = dataclasses.fields(laid)
    for f in fields:
        if not f.init or f.kw_only:
            raise TypeError(f"{cls.__name__}.{f.name}: init=False and kw_only fields are not supported")
    laid.__init__ = _init_fn(laid, fields, frozen)
    laid._record_repr_names = tuple(f.name for f in fields if f.repr)
    laid._record_compare_key = staticmethod(_key(tuple(f.name for f in fields if f.compare)))
    if "__repr__" not in own:
        laid.__repr__ = _repr
    if "__eq__" not in own:
        laid.__eq__ = _eq
    # As dataclass reads it: a __hash__ = None that Python set because the class defines __eq__
    # is not an explicit one.
    explicit_hash = "__hash__" in own and not (own["__hash__"] is None and "__eq__" in own)
    if frozen:
        laid._record_class = laid
        hashed = tuple(f.name for f in fields if (f.compare if f.hash is None else f.hash))
        laid._record_hash_key = staticmethod(_key(hashed))
        if not explicit_hash:
            laid.__hash__ = _hash
        laid.__setattr__ = _frozen_setattr
        laid.__delattr__ = _frozen_delattr
        if "__getstate__" not in own:
            laid.__getstate__ = _getstate
        if "__setstate__" not in own:
            laid.__setstate__ = _setstate
    elif not explicit_hash:
        laid.__hash__ = None  # eq without frozen: unhashable, as dataclass makes it
    laid.__doc__ = doc if doc else f"{cls.__name__}({', '.join(f.name for f in fields)})"
    result: type[T] = laid
    return result


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, Field))
def record(cls: type[T]) -> type[T]:
    """``@dataclass(frozen=True, slots=True)``, compiled once (see the module's docstring)."""
    return _build(cls, frozen=True)


@dataclass_transform(field_specifiers=(dataclasses.field, Field))
def mutable_record(cls: type[T]) -> type[T]:
    """``@dataclass(slots=True)``, compiled once (see the module's docstring)."""
    return _build(cls, frozen=False)

"""companion.records against the standard dataclass it stands in for, class body for class body."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import pickle
from dataclasses import FrozenInstanceError, InitVar, dataclass, field
from typing import Any, ClassVar

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.config import default_config_path, load_config
from companion.mavlink import messages as mm
from companion.records import mutable_record, record


def _pair(body: dict[str, Any], annotations: dict[str, str], *, frozen: bool) -> tuple[type, type]:
    """The same class body made by dataclass and by record (each its own class named `P`)."""
    def make() -> type:
        return type("P", (), {**body, "__annotations__": dict(annotations), "__module__": __name__,
                              "__qualname__": "P"})
    ours = (record if frozen else mutable_record)(make())
    theirs = dataclass(frozen=frozen, slots=True)(make())
    return ours, theirs


_BODY: dict[str, Any] = {"b": 3, "c": field(default_factory=lambda: [1, 2]), "d": field(default="x", repr=False),
                         "e": field(default=0.5, compare=False)}
_ANN = {"a": "float", "b": "int", "c": "list[int]", "d": "str", "e": "float"}


@pytest.mark.parametrize("frozen", [True, False])
def test_the_same_class_as_dataclass(frozen: bool) -> None:
    ours, theirs = _pair(_BODY, _ANN, frozen=frozen)
    x, y = ours(1.0), theirs(1.0)
    assert repr(x) == repr(y) == "P(a=1.0, b=3, c=[1, 2], e=0.5)"
    assert [f.name for f in dataclasses.fields(x)] == [f.name for f in dataclasses.fields(y)]
    assert ours.__match_args__ == theirs.__match_args__ == ("a", "b", "c", "d", "e")
    assert ours.__slots__ == theirs.__slots__ and not hasattr(x, "__dict__")
    assert str(inspect.signature(ours)) == str(inspect.signature(theirs)).replace(
        "_HAS_DEFAULT_FACTORY", "<factory>")  # (a: 'float', b: 'int' = 3, c: 'list[int]' = <factory>, …)
    assert x.c is not ours(2.0).c  # a fresh default per instance
    assert dataclasses.asdict(x) == dataclasses.asdict(y)
    assert dataclasses.replace(x, b=7) == ours(1.0, 7)
    assert x == ours(1.0, e=9.0)  # compare=False field ignored
    assert x != ours(1.0, 4) and x != y and (x == y) is False  # another class is never equal
    assert ours(a=2.0, b=1, c=[], d="y", e=0.0) == ours(2.0, 1, [], "y", 0.0)
    with pytest.raises(TypeError):
        ours()
    with pytest.raises(TypeError):
        ours(1.0, 2, [], "s", 0.1, 9)
    for obj in (copy.copy(x), copy.deepcopy(x)):
        assert obj == x and type(obj) is ours
    if frozen:
        assert hash(ours(1.0, 2, (3,))) == hash(theirs(1.0, 2, (3,)))  # type: ignore[arg-type]
        for obj in (x, y):
            with pytest.raises(FrozenInstanceError, match="cannot assign to field 'a'"):
                obj.a = 2.0
            with pytest.raises(FrozenInstanceError, match="cannot delete field 'b'"):
                del obj.b
        with pytest.raises(FrozenInstanceError):  # (3.11's own raises TypeError from its super() here)
            x.not_a_field = 1
    else:
        x.a = 5.0
        assert x.a == 5.0 and x == ours(5.0)
        with pytest.raises(TypeError):
            hash(x)
        assert ours.__hash__ is None and theirs.__hash__ is None


@record
class FrozenSample:
    a: float
    b: list[int] = field(default_factory=list)


@mutable_record
class MutableSample:
    a: float
    b: list[int] = field(default_factory=list)


@pytest.mark.parametrize("cls", [FrozenSample, MutableSample])
def test_pickled_and_copied(cls: type) -> None:
    x = cls(1.5, [1])
    for obj in (pickle.loads(pickle.dumps(x)), copy.copy(x), copy.deepcopy(x)):
        assert obj == x and type(obj) is cls and obj.b == [1]
    assert copy.copy(x).b is x.b and copy.deepcopy(x).b is not x.b


@given(st.integers(), st.floats(allow_nan=False), st.text(max_size=8), st.lists(st.integers(), max_size=3))
def test_repr_eq_hash_agree_with_dataclass(a: int, b: float, c: str, d: list[int]) -> None:
    ours, theirs = _pair({}, {"a": "int", "b": "float", "c": "str", "d": "tuple[int, ...]"}, frozen=True)
    x, y = ours(a, b, c, tuple(d)), theirs(a, b, c, tuple(d))
    assert repr(x) == repr(y)
    assert hash(x) == hash(y)
    assert (x == ours(a, b, c, tuple(d))) and (y == theirs(a, b, c, tuple(d)))
    assert (x == ours(a + 1, b, c, tuple(d))) is False


def test_a_repr_that_meets_itself() -> None:
    ours, theirs = _pair({}, {"items": "list[object]"}, frozen=False)
    x, y = ours([1]), theirs([1])
    x.items.append(x)
    y.items.append(y)
    assert repr(x) == repr(y) == "P(items=[1, ...])"


def test_one_and_no_fields() -> None:
    one, one_dc = _pair({}, {"v": "int"}, frozen=True)
    assert hash(one(4)) == hash(one_dc(4)) and one(4) == one(4) and one(4) != one(5)
    none, none_dc = _pair({}, {}, frozen=True)
    assert none() == none() and hash(none()) == hash(none_dc()) and repr(none()) == repr(none_dc()) == "P()"


def test_arrays_compare_as_dataclass_does() -> None:
    ours, theirs = _pair({}, {"v": "object", "w": "object"}, frozen=True)
    a = np.zeros(3)
    assert ours(a, 1) == ours(a, 1) and theirs(a, 1) == theirs(a, 1)  # the same object: identity
    for cls in (ours, theirs):
        with pytest.raises(ValueError, match="ambiguous"):
            _ = cls(np.zeros(3), 1) == cls(np.zeros(3), 1)


def test_the_class_own_methods_win() -> None:
    @record
    class P:
        a: int
        scale: ClassVar[int] = 10

        def __repr__(self) -> str:
            return f"P<{self.a}>"

        def __post_init__(self) -> None:
            if self.a < 0:
                raise ValueError("a < 0")

    assert repr(P(1)) == "P<1>" and [f.name for f in dataclasses.fields(P)] == ["a"]
    with pytest.raises(ValueError, match="a < 0"):
        P(-1)


def test_a_docstring_is_kept_or_made() -> None:
    @record
    class Q:
        """Said."""
        a: int

    @record
    class R:
        a: int
        b: int = 2

    assert Q.__doc__ == "Said." and R.__doc__ == "R(a, b)"


def test_what_it_does_not_do_is_refused() -> None:
    with pytest.raises(TypeError, match="init=False"):
        @record
        class A:
            a: int = field(init=False, default=1)

    with pytest.raises(TypeError, match="InitVar"):
        @record
        class B:
            a: InitVar[int]

    @dataclass
    class Base:
        a: int

    with pytest.raises(TypeError, match="inherit"):
        @record
        class C(Base):
            b: int = 0

    with pytest.raises(TypeError, match="__setattr__"):
        @record
        class D:
            a: int

            def __setattr__(self, name: str, value: object) -> None:
                pass


def test_the_products_records_are_frozen_and_slotted() -> None:
    cfg = load_config(default_config_path())
    with pytest.raises(FrozenInstanceError):
        cfg.filter = cfg.filter  # type: ignore[misc]
    assert dataclasses.replace(cfg.filter, method=cfg.filter.method) == cfg.filter
    assert pickle.loads(pickle.dumps(cfg)) == cfg
    assert not hasattr(cfg, "__dict__") and not hasattr(mm.Heartbeat.__init__, "__wrapped__")

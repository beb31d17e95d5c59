"""A faster ``__init__`` for the frozen, slotted dataclasses made once per control cycle.

A frozen dataclass's generated ``__init__`` stores each field with
``object.__setattr__(self, name, value)`` (its ``__setattr__`` refuses); at 5-11 fields that
is 0.5-1.5 us per object, and the loop makes several per cycle (the estimate, the controller's
status, the cycle's result). :func:`fast_init` gives such a class an ``__init__`` with the same
signature and defaults that stores through the slots' own descriptors instead, about half the
time. Nothing else changes: the class stays frozen (assignment still raises), and its
``__eq__``, ``__hash__``, ``__repr__`` and ``dataclasses.replace`` are the dataclass's.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

__all__ = ["fast_init"]

T = TypeVar("T")


def fast_init(cls: type[T]) -> type[T]:
    """Replace the ``__init__`` of a frozen, slotted dataclass (applied above ``@dataclass``).

    Only plain fields are supported: no ``default_factory``, ``init=False`` field,
    ``InitVar`` or ``__post_init__`` (TypeError otherwise, when the class is defined)."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen or "__slots__" not in cls.__dict__:
        raise TypeError(f"fast_init needs a frozen dataclass with slots, not {cls.__name__}")
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"fast_init: {cls.__name__} has a __post_init__")
    names: list[str] = []
    ns: dict[str, Any] = {}
    args: list[str] = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if not f.init or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"fast_init: {cls.__name__}.{f.name} needs the generated __init__")
        names.append(f.name)
        ns[f"_set_{f.name}"] = cls.__dict__[f.name].__set__  # the slot's member descriptor
        if f.default is dataclasses.MISSING:
            args.append(f.name)
        else:
            ns[f"_default_{f.name}"] = f.default
            args.append(f"{f.name}=_default_{f.name}")
    body = "".join(f"    _set_{n}(self, {n})\n" for n in names) or "    pass\n"
    exec(f"def __init__(self, {', '.join(args)}):\n{body}", ns)
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__doc__ = f"Store the fields of {cls.__name__} (see :func:`qst_mav.records.fast_init`)."
    setattr(cls, "__init__", init)  # noqa: B010 - a class attribute, not an instance one
    return cls

"""fast_init: the same objects as the dataclass's own __init__, still frozen."""

from __future__ import annotations

import dataclasses

import pytest

from qst_mav.control.interface import ControlStatus
from qst_mav.pipeline import CycleResult
from qst_mav.records import fast_init
from qst_mav.samples import AttitudeSample


@dataclasses.dataclass(frozen=True, slots=True)
class _Plain:
    a: float
    b: tuple[float, float]
    c: str | None = None
    d: int = 7


@fast_init
@dataclasses.dataclass(frozen=True, slots=True)
class _Fast:
    a: float
    b: tuple[float, float]
    c: str | None = None
    d: int = 7


def _fields(o: object) -> tuple[object, ...]:
    return tuple(getattr(o, f.name) for f in dataclasses.fields(o))  # type: ignore[arg-type]


def test_fields_defaults_and_keywords_are_the_dataclass_ones() -> None:
    for args, kw in (
        ((1.0, (2.0, 3.0)), {}),
        ((1.0, (2.0, 3.0), "x"), {"d": 9}),
        ((0.5,), {"b": (1.0, 1.0)}),
    ):
        assert _fields(_Fast(*args, **kw)) == _fields(_Plain(*args, **kw))
    with pytest.raises(TypeError):
        _Fast(1.0)  # b missing, as for the generated __init__


def test_the_classes_stay_frozen_and_compare_as_before() -> None:
    s = AttitudeSample(1.5, (1.0, 0.0, 0.0, 0.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.t_s = 2.0  # type: ignore[misc]
    assert s == AttitudeSample(1.5, (1.0, 0.0, 0.0, 0.0)) and hash(s) == hash(
        AttitudeSample(1.5, (1.0, 0.0, 0.0, 0.0))
    )
    assert dataclasses.replace(s, t_s=3.0).t_s == 3.0
    r = CycleResult((0.1, 0.2, 0.3), (1.0, 2.0, 3.0), None, None, rejected="nan")
    assert (r.ref, r.tau_cmd_nm, r.sat_mask, r.rejected, r.controlled) == (
        None,
        (0.0, 0.0, 0.0),
        0,
        "nan",
        True,
    )
    st = ControlStatus(
        (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (4.0, 5.0, 6.0), (False, True, False), 12.5
    )
    assert "error_deg=12.5" in repr(st)


def test_refuses_what_it_cannot_copy() -> None:
    @dataclasses.dataclass(frozen=True)
    class NoSlots:
        a: int

    @dataclasses.dataclass(frozen=True, slots=True)
    class Factory:
        a: list[int] = dataclasses.field(default_factory=list)

    for cls in (NoSlots, Factory):
        with pytest.raises(TypeError):
            fast_init(cls)

"""The derived-configuration writer: what it writes reads back as the same TOML, whatever the
keys and strings hold, and what TOML cannot carry for qst-mav is refused with the key named."""

from __future__ import annotations

import math
import tomllib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from qst_mav import configfile
from qst_mav.config import ConfigError

_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
_scalar = st.one_of(
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=False, allow_infinity=False),
    _text,
)
_table = st.dictionaries(
    _text,
    st.one_of(_scalar, st.lists(_scalar.filter(lambda v: isinstance(v, float)), max_size=3)),
    max_size=4,
)


@given(st.dictionaries(_text, st.one_of(_scalar, _table), max_size=5))
def test_dumps_round_trips_odd_keys_and_strings(raw):
    assert tomllib.loads(configfile.dumps(raw)) == raw


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_dumps_refuses_non_finite_numbers_naming_the_key(bad):
    with pytest.raises(ConfigError, match=r"controller\.k1\[1\]"):
        configfile.dumps({"controller": {"k1": [1.0, bad, 2.0]}})

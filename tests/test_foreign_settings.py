"""The settings of the networks rebuilt from other frameworks (checkpoint layouts of
``FOREIGN_LAYOUTS``) go to and from checkpoint data through one pair of functions
(``settings_to_dict`` / ``settings_from_dict``): plain lists out, validated tuples in, and one
clear error for data that is not such a table."""

from __future__ import annotations

import dataclasses

import pytest

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import FOREIGN_LAYOUTS, MAX_LIST_SETTING, foreign_layout

LAYOUTS = sorted(FOREIGN_LAYOUTS)


def _settings_of_type(settings_class, prefix: str) -> list[str]:
    return [f.name for f in dataclasses.fields(settings_class) if str(f.type).startswith(prefix)]


@pytest.mark.parametrize("name", LAYOUTS)
def test_settings_round_trip_as_plain_data(name):
    settings_class = foreign_layout(name).config_class
    settings = settings_class()
    data = settings.to_dict()
    assert not any(isinstance(value, tuple) for value in data.values())  # lists: what a weights_only load gives back
    assert settings_class.from_dict(data) == settings


@pytest.mark.parametrize("name", LAYOUTS)
def test_data_that_is_not_the_settings_table_is_refused_by_name(name):
    settings_class = foreign_layout(name).config_class
    data = settings_class().to_dict()
    with pytest.raises(HnfUsageError, match="not a table"):
        settings_class.from_dict([data])
    with pytest.raises(HnfUsageError, match=r"unknown field settings \['zz_extra'\]"):
        settings_class.from_dict({**data, "zz_extra": 1})
    for list_setting in _settings_of_type(settings_class, "tuple"):
        for bad in ("4", [0] * (MAX_LIST_SETTING + 1)):
            with pytest.raises(HnfUsageError, match=f"{list_setting} must be a list of at most"):
                settings_class.from_dict({**data, list_setting: bad})
    integer_settings = _settings_of_type(settings_class, "int")
    assert integer_settings, "every layout has an integer setting (a width, a level count)"
    with pytest.raises(HnfUsageError):  # a word where a number belongs: the check's error, or "not usable"
        settings_class.from_dict({**data, integer_settings[0]: "wide"})

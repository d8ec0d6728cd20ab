"""The campaign command's options: the solver names come from the solver methods table."""

from __future__ import annotations

import pytest

from uwb_companion.commands.campaign import _solvers
from uwb_companion.errors import ConfigError
from uwb_companion.solver import METHODS


def test_solvers_option_takes_every_method_of_the_table() -> None:
    names = tuple(METHODS)
    assert _solvers(",".join(names)) == names
    assert _solvers(" toa, default ,") == ("toa", "default")


@pytest.mark.parametrize("text", ["simplex", "default,NM", ",", ""])
def test_solvers_option_refuses_unknown_or_empty(text: str) -> None:
    with pytest.raises(ConfigError, match="--solvers"):
        _solvers(text)

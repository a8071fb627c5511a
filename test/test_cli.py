"""The error policy of the lhdyn command: bad input is one line and exit 2, a bug keeps its traceback."""
from __future__ import annotations

import sys
import types

import pytest

from lhdyn_ros import cli
from lhdyn_ros.errors import DataError, UsageError


@pytest.fixture
def command(monkeypatch):
    """``lhdyn fake`` whose run raises what the test puts in ``raised``."""
    raised = []
    module = types.ModuleType("lhdyn_fake_command")
    module.add_arguments = lambda p: p.add_argument("--x", type=int, default=0)

    def run(args):
        raise raised[0]
    module.run = run
    monkeypatch.setitem(sys.modules, module.__name__, module)
    monkeypatch.setitem(cli.COMMANDS, "fake", (module.__name__, "a command for this test"))
    return raised


@pytest.mark.parametrize("error", [UsageError("must be >= 1, got 0", "--x", hint="see --help"),
                                   DataError("truncated", "a.mcap", "/odom")])
def test_bad_input_is_one_line_and_exit_2(command, capsys, error):
    command.append(error)
    assert cli.main(["fake"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"lhdyn fake: error: {error.line()}"]


@pytest.mark.parametrize("error", [ValueError("operands could not be broadcast together"), KeyError("dv")])
def test_any_other_exception_is_a_bug_and_keeps_its_traceback(command, error):
    command.append(error)
    with pytest.raises(type(error)):
        cli.main(["fake"])


def test_options_that_do_not_go_together_are_a_usage_error(capsys):
    assert cli.main(["train", "--dataset", "D", "--out", "R", "--parametrisation", "paper", "--observer"]) == 2
    line = capsys.readouterr().err.strip()
    assert line.startswith("lhdyn train: error: options: observer needs prior 'physics'")

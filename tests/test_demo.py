"""The `abot fk-demo` command: it runs, agrees with Pinocchio, and fails cleanly."""

import pytest

from abot.cli import main


@pytest.mark.parametrize("arm", ["panda", "kinova"])
def test_demo_agrees_with_pinocchio(arm, capsys):
    assert main(["fk-demo", "--arm", arm, "--steps", "300"]) == 0
    out = capsys.readouterr().out
    assert "abot_core and Pinocchio agree" in out


def test_unknown_arm_is_a_clean_error(capsys):
    assert main(["fk-demo", "--arm", "atlas"]) == 2
    assert "no arm 'atlas'" in capsys.readouterr().err

"""The data commands' errors begin with the program's name and a user error exits with status 2.

``generate`` prints its refusals itself (it returns the exit status); the others raise into
``cli.run_main`` (``features``: tests/data/test_features.py).
"""

import pytest

from torchrl_riskworld.data import generate as generate_command
from torchrl_riskworld.data.generate import main
from torchrl_riskworld.data.generation import OutDirRefused
from torchrl_riskworld.data.lock import LockHeld

PROG = "python -m torchrl_riskworld.data.generate"
ARGS = ["--clips-per-type", "1", "--seed", "0", "--workers", "1", "--no-render", "--no-progress"]


@pytest.mark.parametrize(
    "refusal",
    [
        LockHeld("/data/.writer.lock: another run is writing here (pid 4242)"),
        OutDirRefused("/data holds files that are not the generator's"),
    ],
    ids=["lock held", "out refused"],
)
def test_a_refused_out_is_one_line_naming_the_command(tmp_path, monkeypatch, capsys, refusal):
    def refuse(*args, **kwargs):
        raise refusal

    monkeypatch.setattr(generate_command, "generate", refuse)
    assert main(["--out", str(tmp_path / "out"), *ARGS]) == 2
    assert capsys.readouterr().err == f"{PROG}: error: {refusal}\n"


def test_stats_of_a_directory_that_is_no_dataset_is_a_user_error_naming_the_command(tmp_path, capsys):
    assert main(["--stats", str(tmp_path / "nothing")]) == 2
    assert capsys.readouterr().err == (
        f"{PROG}: error: {tmp_path / 'nothing' / 'clips'}: missing (not a generated dataset?)\n"
    )

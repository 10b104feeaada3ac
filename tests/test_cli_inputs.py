"""Bad input at the command line: one clear error line, a non-zero exit, nothing created."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sgdapp.app.cli import main


def run(capsys, *argv: str) -> tuple[int, str]:
    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse's own usage errors
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err


@pytest.mark.parametrize(("args", "needle"), [
    (("--region-scale", "inf"), "region scale must be in"),
    (("--region-scale", "nan"), "region scale must be in"),
    (("--region-scale", "100"), "region scale must be in"),
    (("--camera-offset", "0,0,1e9,0,0,0"), "out of range"),
    (("--camera-offset", "0,0,0,0,0,720"), "out of range"),
    (("--camera-offset", "0,0,nan,0,0,0"), "not finite"),
])
def test_eval_refuses_values_out_of_range(tmp_path, capsys, args, needle):
    rc, err = run(capsys, "eval", "--ckpt", str(tmp_path), "--task", "push", *args)
    assert rc == 2 and needle in err and "Traceback" not in err


@pytest.mark.parametrize("command", [["eval", "--task", "push"], ["deploy", "--headless", "--mask", "oracle"]])
def test_a_checkpoint_path_that_is_a_file_says_so(tmp_path, capsys, command):
    f = tmp_path / "model.safetensors"
    f.write_bytes(b"not a folder")
    rc, err = run(capsys, command[0], "--ckpt", str(f), *command[1:])
    assert rc == 2
    assert "is a file" in err and "checkpoint folder" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]  # nothing created beside it


NUMERIC_FLAGS = {
    "eval": ["--episodes", "--region-scale", "--seed", "--camera-offset"],
    "deploy": ["--episodes", "--max-steps", "--seed", "--width", "--height", "--port-offset"],
    "train": ["--steps", "--batch", "--lr", "--points", "--pixel-stride", "--threads", "--crop"],
}
HOSTILE = st.one_of(
    st.sampled_from(["inf", "-inf", "nan", "1e309", "-1", "0", "", "1,2", "0x10", "9" * 40, "1e9,1e9,1e9,1,1,1"]),
    st.text(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**12), max_value=10**12).map(str),
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(sorted(NUMERIC_FLAGS)), data=st.data())
def test_hostile_values_never_give_a_traceback(tmp_path_factory, capsys, command, data):
    """Every numeric flag of the commands that act on a checkpoint or dataset, fed hostile text: the
    command ends with an error line (usage error or a clear refusal), never an unexpected exception."""
    flag = data.draw(st.sampled_from(NUMERIC_FLAGS[command]))
    value = data.draw(HOSTILE)
    missing = tmp_path_factory.getbasetemp() / "does-not-exist"
    argv = {"eval": ["eval", "--ckpt", str(missing), "--task", "push"],
            "deploy": ["deploy", "--ckpt", str(missing), "--headless", "--mask", "oracle"],
            "train": ["train", str(missing), "--out", str(missing / "ckpt"), "--headless"]}[command]
    rc, err = run(capsys, *argv, f"{flag}={value}")
    assert rc == 2, err
    assert "error:" in err and "Traceback" not in err
    assert not missing.exists()


def test_record_into_a_folder_of_other_files_is_refused_and_leaves_it_alone(tmp_path, capsys):
    own = tmp_path / "thesis"
    own.mkdir()
    (own / "notes.txt").write_text("mine")
    rc, err = run(capsys, "record", "--robot", "sim", "--teleop", "expert", "--task", "push", "--episodes", "1",
                  "--out", str(own), "--headless", "--width", "64", "--height", "48")
    assert rc == 2 and "not a dataset" in err and "Traceback" not in err
    assert sorted(p.name for p in own.iterdir()) == ["notes.txt"]


def test_an_interrupted_create_can_be_created_again(tmp_path):
    from sgdapp.recorder.dataset import Dataset

    root = tmp_path / "ds"
    (root / "episodes").mkdir(parents=True)
    (root / ".lock").touch()
    assert Dataset.create(root).entries == []

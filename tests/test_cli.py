"""The train and evaluate commands: a tiny run on the shipped sample, resumable, and clear exits."""
import numpy as np
import pytest

from cape_lite import cli
from cape_lite.train import checkpoint
from cape_lite.data.synthcape import SAMPLE_PATH
from cape_lite.body.smpl import load_body_cached


def test_train_command_runs_resumes_and_exports(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--profile", "ci", "--data", str(SAMPLE_PATH), "--out", str(out), "--epochs", "1"]
    assert cli.main(args) == 0
    assert "held-out sequences" in capsys.readouterr().out
    assert checkpoint.load_checkpoint(out / "checkpoint.pt")[1]["epoch"] == 1
    gen = tmp_path / "gen.pt"
    assert cli.main(args[:-1] + ["2", "--resume", "--export", str(gen)]) == 0
    _, info = checkpoint.load_checkpoint(gen)
    assert info["epoch"] == 2 and not info["has_discriminator"]


def test_commands_exit_2_on_bad_input(tmp_path, capsys):
    missing = tmp_path / "nope.npz"
    assert cli.main(["train", "--profile", "ci", "--data", str(missing), "--out", str(tmp_path / "r")]) == 2
    assert "nope.npz" in capsys.readouterr().err
    assert cli.main(["train", "--profile", "ci", "--body", "openbody-7k", "--out", str(tmp_path / "r")]) == 2
    assert "--body needs --data" in capsys.readouterr().err
    # a dataset packed on another body than the network's
    assert cli.main(["train", "--profile", "ci", "--data", str(SAMPLE_PATH), "--body", "openbody-7k",
                     "--out", str(tmp_path / "r")]) == 2
    assert "error:" in capsys.readouterr().err


def test_synth_command_sizes_the_dataset(tmp_path, capsys):
    from cape_lite.data.datasets import load
    out = tmp_path / "tiny.npz"
    assert cli.main(["synth", "--profile", "ci", "--subjects", "1", "--sequences", "1", "--frames", "2",
                     "--out", str(out)]) == 0
    data = load(out, load_body_cached("openbody-2k"))
    # one subject's 4 outfits × (1 training-motion + ci's 1 held-out-motion sequence), and ci's one
    # unseen subject's 4 outfits × 1 sequence, 2 frames each
    assert len(data.sequences()) == 4 * 2 + 4 * 1 and len(data) == 2 * 12
    assert len(np.unique(data.outfit_id)) == 8 and set(data.subject.tolist()) == {0, 1}
    assert cli.main(["synth", "--profile", "ci", "--sequences", "0", "--out", str(tmp_path / "x.npz")]) == 2
    assert "--sequences must be ≥ 1" in capsys.readouterr().err


def test_explore_help_describes_the_page_and_its_labels(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["explore", "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for words in ("latent-space explorer", "principal axes", "temperature", "|D| (mm)", "kept in its address"):
        assert words in out, words

import gzip
import json

import pytest

from aqf.cli import main


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert all(c in out for c in ("sim", "config", "reproduce", "serve", "client"))


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["sim", "render", "--scenario", "nope", "--out", "{tmp}/r"], "unknown scenario 'nope'"),
        (["sim", "render", "--probe", "hallway", "--domain", "moon", "--out", "{tmp}/r"], "unknown domain 'moon'"),
        (["sim", "episodes", "--scenario", "objectnav", "--out", "{tmp}/e.json"], "must end in .json.gz"),
        (["config", "show", "--set", "sim.robot.radius=abc"], "sim.robot.radius' expects float"),
        (["sim", "render", "--probe", "hallway", "--out", "/proc/no/such/dir"], "cannot be created"),
        (["data", "generate", "--split", "moon", "--episodes", "2", "--out", "{tmp}/d"], "unknown split 'moon'"),
        (
            [
                "data",
                "generate",
                "--split",
                "train",
                "--episodes",
                "2",
                "--set",
                "data.labeler.kind=gpt",
                "--out",
                "{tmp}/d",
            ],
            "data.labeler.kind' must be one of",
        ),
        (["data", "import-habitat", "{tmp}/nothing", "--out", "{tmp}/d"], "is not a directory"),
        (["data", "inspect", "{tmp}/nothing"], "does not exist"),
        (["backbone", "info", "{tmp}/nothing"], "is not a directory"),
        (["train", "backbone", "--data", "{tmp}/nothing", "--out", "{tmp}/o"], "does not exist"),
        (["train", "policy", "--data", "{tmp}/nothing", "--out", "{tmp}/o"], "does not exist"),
        (
            ["train", "policy", "--data", "{tmp}/nothing", "--out", "{tmp}/o", "--set", "policy.head.sampler=euler"],
            "unknown policy.head.sampler 'euler'",
        ),
        (["backbone", "build-random", "--shape", "qwen9", "--out", "{tmp}/o"], "unknown backbone shape 'qwen9'"),
        (["reproduce", "--preset", "nope", "--out", "{tmp}/r"], "unknown preset 'nope'"),
        (
            ["reproduce", "--out", "{tmp}/r", "--set", "reproduce.analysis_split=moon"],
            "reproduce.analysis_split must be",
        ),
        (["serve", "--checkpoint", "{tmp}/nothing"], "nothing' is not a directory"),
        (["bench", "train", "--variants", "warp=9"], "unknown training-step variant(s) warp=9; choose from"),
    ],
)
def test_bad_input_is_one_line_error(argv, msg, tmp_path, capsys):
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and msg in err and len(err.splitlines()) == 1
    assert not any(tmp_path.iterdir())  # nothing half-written


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["train", "backbone", "--data", "d", "--out", "o", "--steps", "0"], "argument --steps: must be >= 1, got 0"),
        (["bench", "backbone", "--batch", "two"], "argument --batch: expected an integer, got 'two'"),
        (["train", "policy", "--data", "d", "--out", "o", "--steps", "0"], "argument --steps: must be >= 1, got 0"),
        (["bench", "train", "--samples", "0"], "argument --samples: must be >= 1, got 0"),
        (["reproduce", "--out", "r", "--seeds", "0"], "argument --seeds: must be >= 1, got 0"),
        (["serve", "--checkpoint", "c", "--queue-size", "0"], "argument --queue-size: must be >= 1, got 0"),
        (["sim", "episodes", "--episodes", "0", "--out", "e.json.gz"], "argument --episodes: must be >= 1, got 0"),
        (
            ["data", "generate", "--split", "train", "--episodes", "0", "--out", "d"],
            "argument --episodes: must be >= 1",
        ),
    ],
)
def test_counts_must_be_positive(argv, msg, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and msg in capsys.readouterr().err


def test_render_and_episodes_commands(tmp_path):
    assert (
        main(
            [
                "sim",
                "render",
                "--probe",
                "object_grounding",
                "--domain",
                "shifted",
                "--segmentation",
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 0
    )
    assert {p.name for p in (tmp_path / "r").iterdir()} == {"view.png", "map.png", "segmentation.png"}
    out = tmp_path / "e.json.gz"
    assert main(["sim", "episodes", "--scenario", "chair_turn_around", "--episodes", "2", "--out", str(out)]) == 0
    data = json.loads(gzip.decompress(out.read_bytes()))
    assert len(data["episodes"]) == 2 and data["aqf"]["stats"]["scenes"] >= 1
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp files left


def test_backbone_commands(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert main(["backbone", "build-tiny", "--out", str(out)]) == 0
    assert {"config.json", "model.safetensors", "tokenizer.json", "processor_config.json"} <= {
        p.name for p in out.iterdir()
    }
    assert main(["backbone", "build-tiny", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["backbone", "info", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["text_hidden_size"] == 256 and info["ids"]["instr_start"] == 7
    assert (
        main(["backbone", "build-random", "--shape", "tiny", "--dtype", "float32", "--out", str(tmp_path / "r")]) == 0
    )

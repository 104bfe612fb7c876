"""Bad arguments of t2mem-collect and t2mem-eval: a usage error naming the field, nothing run."""

from __future__ import annotations

from pathlib import Path

import pytest

from t2mem_client.tasks import TASKS
from t2mem_evaluation import cli as eval_cli
from t2mem_evaluation import collect
from t2mem_evaluation.conditions import default_conditions, task_conditions


def _usage_error(fn, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        fn(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_collect_refuses_unknown_task_and_negative_tail(tmp_path: Path, capsys):
    out = tmp_path / "ds"
    err = _usage_error(collect.main, ["--task", "Nope", "--episodes", "1", "--out", str(out)], capsys)
    assert "--task" in err and "VideoUnmask" in err
    err = _usage_error(collect.main, ["--episodes", "1", "--tail-steps", "-1", "--out", str(out)], capsys)
    assert "--tail-steps" in err
    assert not out.exists()


def test_eval_refuses_missing_checkpoint_and_unknown_tasks(tmp_path: Path, capsys):
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path / "missing")], capsys)
    assert "--ckpt" in err and "config.json" in err
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path), "--task", "MoveCubes"], capsys)
    assert "--task" in err and "MoveCube" in err
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path), "--episodes", "0"], capsys)
    assert "--episodes" in err


CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny-unmask"
SERVER = ["--ckpt", "ckpt", "--server", "127.0.0.1:1"]


@pytest.mark.parametrize("task", sorted(TASKS))
def test_eval_accepts_every_task_with_its_default_conditions(task):
    args = eval_cli.parse_args([*SERVER, "--task", task])
    assert args.task == task and args.conditions == list(default_conditions(task))
    assert set(args.conditions) <= set(task_conditions(task)) and "normal" in args.conditions
    for difficulty in TASKS[task].difficulties:
        assert (
            eval_cli.parse_args([*SERVER, "--task", task, "--difficulty", difficulty]).difficulty
            == difficulty
        )


@pytest.mark.parametrize(
    "argv, field, named",
    [
        (["--task", "MoveCube", "--difficulty", "easy-continuous"], "--difficulty", "MoveCube has easy"),
        (
            ["--task", "ButtonUnmask", "--conditions", "normal", "conflict"],
            "--conditions conflict",
            "no_exec_writes",
        ),
        (["--task", "StopCube", "--conditions", "empty"], "--conditions empty", "normal"),
        (["--task", "StopCube", "--privileged-prompt"], "--privileged-prompt", "StopCube"),
    ],
)
def test_eval_refuses_conditions_and_difficulties_a_task_does_not_define(argv, field, named, capsys):
    err = _usage_error(eval_cli.parse_args, [*SERVER, *argv], capsys)
    assert field in err and named in err


def test_collect_refuses_a_difficulty_the_task_does_not_have(tmp_path: Path, capsys):
    out = tmp_path / "ds"
    argv = ["--task", "StopCube", "--difficulty", "easy-continuous", "--episodes", "1", "--out", str(out)]
    err = _usage_error(collect.main, argv, capsys)
    assert "--difficulty easy-continuous" in err and "StopCube has easy, medium, hard" in err
    assert not out.exists()


def _trained_checkpoint(tmp_path: Path, first: int, last: int, difficulty: str = "easy") -> Path:
    """A checkpoint folder whose training record lists VideoUnmask seeds ``first..last``."""
    import json
    import shutil

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    shutil.copy(CHECKPOINT / "config.json", ckpt / "config.json")
    record = {"data": {"task": "VideoUnmask", "difficulty": difficulty, "seeds": [first, last]}}
    (ckpt / "training.json").write_text(json.dumps(record))
    return ckpt


def test_eval_refuses_seeds_the_checkpoint_was_trained_on(tmp_path: Path, capsys):
    ckpt = _trained_checkpoint(tmp_path, 0, 100_002)
    out = tmp_path / "eval"
    code = eval_cli.main(["--ckpt", str(ckpt), "--episodes", "5", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "3 of the evaluation's seeds (100000..100002) were trained on" in err
    assert "--first-seed after 100002" in err and "--allow-trained-seeds" in err
    assert not out.exists()  # nothing ran


def test_the_donor_pool_is_checked_with_conflict_only(tmp_path: Path):
    ckpt = _trained_checkpoint(tmp_path, 100_010, 100_010)  # a donor of 5 targets, not a target
    with_conflict = eval_cli.parse_args(["--ckpt", str(ckpt), "--episodes", "5"])
    without = eval_cli.parse_args(["--ckpt", str(ckpt), "--episodes", "5", "--conditions", "normal"])
    held = eval_cli.held_out(ckpt, "VideoUnmask", "easy", eval_cli.checked_seeds(with_conflict))
    assert held["trained_on"] == [100_010]
    held = eval_cli.held_out(ckpt, "VideoUnmask", "easy", eval_cli.checked_seeds(without))
    assert held["trained_on"] == [] and held["checked_seeds"] == [100_000, 100_004]
    (tmp_path / "o").mkdir()
    other = _trained_checkpoint(tmp_path / "o", 100_000, 100_004, difficulty="medium")
    held = eval_cli.held_out(other, "VideoUnmask", "easy", eval_cli.checked_seeds(without))
    assert held["trained_on"] == [] and held["trained"] == {"medium": [100_000, 100_004, 5]}


def test_held_out_seeds_of_the_bundled_checkpoint():
    """Its three training steps' records: VideoUnmask easy 0..119 (steps 1, 2) and easy-continuous
    0..1499 (step 3), ButtonUnmask easy-continuous 0..1499 (step 3)."""
    ckpt = CHECKPOINT
    targets = list(range(100_000, 100_210))
    held = eval_cli.held_out(ckpt, "VideoUnmask", "easy-continuous", targets)
    assert held["trained_on"] == []
    assert held["trained"] == {"easy": [0, 119, 120], "easy-continuous": [0, 1499, 1500]}
    assert held["records"] == [
        "training-1-videounmask.json",
        "training-2-videounmask-tail.json",
        "training.json",
    ]
    held = eval_cli.held_out(ckpt, "ButtonUnmask", "easy-continuous", targets)
    assert held["trained_on"] == [] and held["trained"] == {"easy-continuous": [0, 1499, 1500]}
    held = eval_cli.held_out(ckpt, "VideoUnmask", "easy", list(range(100, 130)))
    assert held["trained_on"] == list(range(100, 120))
    held = eval_cli.held_out(ckpt, "ButtonUnmask", "easy-continuous", list(range(1490, 1510)))
    assert held["trained_on"] == list(range(1490, 1500))


def test_eval_pi05_needs_a_memory_off_server_beside_a_given_one(tmp_path: Path, capsys):
    """``pi05`` ("pi0.5 (no memory)") is defined for every task, run only when asked (a second,
    --memory off server), and with --server it needs --pi05-server."""
    for name in TASKS:
        assert "pi05" in task_conditions(name) and "pi05" not in default_conditions(name)
    argv = ["--ckpt", str(tmp_path), "--server", "127.0.0.1:1", "--conditions", "normal", "pi05"]
    err = _usage_error(eval_cli.parse_args, argv, capsys)
    assert "--pi05-server" in err and "--memory off" in err
    args = eval_cli.parse_args([*argv, "--pi05-server", "127.0.0.1:2"])
    assert args.conditions == ["normal", "pi05"] and args.pi05_server == "127.0.0.1:2"

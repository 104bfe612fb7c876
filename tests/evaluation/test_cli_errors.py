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

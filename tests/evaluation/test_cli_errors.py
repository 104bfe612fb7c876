"""Bad arguments of t2mem-collect and t2mem-eval: a usage error naming the field, nothing run."""

from __future__ import annotations

from pathlib import Path

import pytest

from evaluation import cli as eval_cli
from evaluation import collect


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


def test_eval_refuses_missing_checkpoint_and_other_tasks(tmp_path: Path, capsys):
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path / "missing")], capsys)
    assert "--ckpt" in err and "config.json" in err
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path), "--task", "MoveCube"], capsys)
    assert "--task" in err
    err = _usage_error(eval_cli.parse_args, ["--ckpt", str(tmp_path), "--episodes", "0"], capsys)
    assert "--episodes" in err

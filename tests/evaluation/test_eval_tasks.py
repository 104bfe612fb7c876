"""t2mem-eval runs every shipped task end to end: one episode per task through a real server.

The shipped configs take 48 prompt tokens, which only VideoUnmask's and the continuous
ButtonUnmask's prompts fit; so the server here serves a random ``tiny`` policy whose config takes
80 (the longest shipped prompt, SwingXtimes', is 74 byte tokens). On the 48-token server the
other tasks are refused with the server's typed message.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from t2mem_client.local_server import LocalServer
from t2mem_client.tasks import TASKS
from t2mem_evaluation import cli as eval_cli


@pytest.fixture(scope="module")
def long_prompt_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalServer]:
    from t2mem.checkpoint import save
    from t2mem.config import get_config
    from t2mem.policy import T2MemPolicy

    cfg = dataclasses.replace(get_config("tiny"), max_prompt_tokens=80)
    out = save(T2MemPolicy(cfg, seed=0), tmp_path_factory.mktemp("ckpt") / "tiny-80")
    s = LocalServer.start(out, ["--threads", "1"])
    try:
        yield s
    finally:
        assert s.stop() == 0, "\n".join(s.output)


def evaluate(server: LocalServer, out: Path, *argv: str) -> tuple[int, dict]:
    code = eval_cli.main(
        [
            *("--ckpt", str(out / "ckpt"), "--server", server.address("grpc")),
            *("--episodes", "1", "--seeds", "1", "--workers", "1", "--retention-episodes", "0"),
            *("--no-progress", "--out", str(out), *argv),
        ]
    )
    doc = json.loads((out / "eval.json").read_text()) if code == 0 else {}
    return code, doc


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_is_evaluated(task, long_prompt_server, tmp_path):
    argv = ["--task", task, "--conditions", "normal"]
    if task == "ButtonUnmask":  # the execution-cue task: its three conditions on a continuous layout
        argv = ["--task", task, "--difficulty", "easy-continuous"]
    code, doc = evaluate(long_prompt_server, tmp_path, *argv)
    assert code == 0
    conditions = ["normal", "no_writes", "no_exec_writes"] if task == "ButtonUnmask" else ["normal"]
    assert list(doc["summary"]) == conditions and doc["meta"]["task"] == task
    assert [o["seed"] for o in doc["outcomes"]] == [eval_cli.FIRST_EVAL_SEED] * len(conditions)
    assert all(o["steps"] >= 1 for o in doc["outcomes"])
    assert (tmp_path / "eval.md").read_text().startswith(f"# T2Mem evaluation: {task}")


def test_prompts_longer_than_the_checkpoint_takes_are_a_usage_error(server, tmp_path, capsys):
    code, _ = evaluate(server, tmp_path, "--task", "SwingXtimes", "--conditions", "normal")
    err = capsys.readouterr().err
    assert code == 2 and "--task SwingXtimes" in err and "at most 48 tokens" in err
    assert not (tmp_path / "eval.json").exists()

"""``t2mem-rollout`` against the live server, the episode GIF, and a local server that cannot start."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from t2mem_client.local_server import LocalServer, LocalServerError
from t2mem_client.rollout import main
from t2mem_client.video import DEMO_BORDER_RGB, tile, write_gif


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_rollout_cli_prints_results_and_writes_the_gif(
    live_server: LocalServer,
    server_token: str,
    transport: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    gif = tmp_path / "episode.gif"
    argv = ["--server", live_server.address(transport), "--transport", transport, "--token", server_token]
    argv += ["--task", "VideoUnmask", "--episodes", "2", "--seed", "4", "--video", str(gif)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "[##########----------] 1/2  seed 4:" in out and "2/2  seed 5:" in out
    assert "success rate: " in out and "/2 = " in out
    assert "  Act " in out and "  Observe " in out and "p99" in out
    assert f"video: {gif} (seed 4: 66 prefix frames, " in out
    with Image.open(gif) as image:
        assert image.size == (256, 128)  # front + wrist at 64 px, enlarged to 128 px tall
        assert image.n_frames > 1


def test_rollout_cli_reports_server_errors(
    live_server: LocalServer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--server", live_server.address("grpc"), "--episodes", "1"]) == 1  # no token
    assert "Unauthenticated" in capsys.readouterr().err


def test_tile_puts_cameras_side_by_side_and_marks_the_prefix(tmp_path: Path) -> None:
    obs = {"images": {"wrist": np.full((20, 30, 3), 200, np.uint8), "front": np.zeros((20, 30, 3), np.uint8)}}
    frame = tile(obs)
    assert (
        frame.shape == (20, 60, 3) and frame[:, :30].max() == 0 and frame[:, 30:].min() == 200
    )  # front first
    marked = tile(obs, demo=True, scale=2)
    assert marked.shape == (40, 120, 3)
    assert tuple(marked[0, 0]) == tuple(marked[-1, 90]) == DEMO_BORDER_RGB
    assert tuple(marked[20, 30]) == (0, 0, 0) and tuple(marked[20, 90]) == (200, 200, 200)
    path = write_gif(tmp_path / "x.gif", [obs] * 3, demo_frames=1)
    with Image.open(path) as image:
        assert image.size == (60 * 7, 20 * 7)  # ceil(128 / 20) = 7
    with pytest.raises(ValueError, match="obs.images"):
        tile({"images": {}})


def test_local_server_that_cannot_start_shows_its_output(tmp_path: Path) -> None:
    with pytest.raises(LocalServerError, match="exited with status 2") as info:
        LocalServer.start(tmp_path / "missing-checkpoint")
    assert "missing-checkpoint" in str(info.value)


def test_rollout_cli_on_a_real_time_clock_with_a_replan_lead(
    live_server: LocalServer, server_token: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--server", live_server.address("grpc"), "--token", server_token, "--episodes", "1"]
    assert main([*argv, "--seed", "2", "--control-hz", "50", "--replan-lead", "auto"]) == 0
    out = capsys.readouterr().out
    assert "real-time at 50 Hz; replan lead auto" in out
    assert "1/1  seed 2:" in out and "\n    late ticks " in out  # the episode's own tick line
    assert "control at 50 Hz, all episodes: late ticks " in out and "act ms between boundaries p50" in out
    assert "start-up (reset to the first action) ms p50" in out and "\n  Act " in out
    # the first chunk ahead is requested a lead before step 32 (the execution horizon): an episode
    # that lasts that long has a background lane (the splice is by time, so where a random model's
    # episode ends depends on the machine's timing)
    steps = int(re.search(r"1/1  seed 2: [^\n]*?, (\d+) steps", out)[1])
    assert "  Act (bg) " in out or steps < 32, out


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--replan-lead", "0"], "--replan-lead: expected 'auto' or control steps >= 1, got '0'"),
        (["--replan-lead", "soon"], "--replan-lead: expected 'auto' or control steps >= 1, got 'soon'"),
        (["--control-hz", "0"], "--control-hz: expected > 0 (Hz), got 0.0"),
    ],
)
def test_rollout_cli_refuses_bad_control_flags(
    flags: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--server", "127.0.0.1:1", *flags])
    assert exc.value.code == 2 and message in capsys.readouterr().err

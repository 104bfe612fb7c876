"""``--device`` and ``--scale`` of the serving benchmarks: refused where they cannot run, and the
random checkpoint of a scale (``t2mem_loadtest.scale``) written once in the serving precision."""

from __future__ import annotations

import pytest
import torch

from t2mem.checkpoint import load
from t2mem.runtime import require_device
from t2mem_loadtest import bench_server, latency
from t2mem_loadtest import load as load_cli
from t2mem_loadtest.scale import scale_checkpoint

NO_CUDA = not torch.cuda.is_available()


@pytest.mark.skipif(not NO_CUDA, reason="checks the refusal on a machine without CUDA")
@pytest.mark.parametrize(
    "parse",
    [
        load_cli.parse_args,
        bench_server.main,
        latency.parse_args,
    ],
    ids=["load", "bench_server", "profile"],
)
def test_cuda_without_a_device_fails_with_a_clear_message(parse, capsys):
    with pytest.raises(SystemExit) as err:
        parse(["--device", "cuda"])
    assert err.value.code == 2
    assert "--device cuda: no CUDA device is available" in capsys.readouterr().err
    assert require_device("cpu") is None and require_device(None) is None


def test_local_server_options_are_refused_with_a_running_server(capsys):
    for extra in (["--device", "cpu"], ["--scale", "tiny"]):
        with pytest.raises(SystemExit):
            load_cli.parse_args(["--server", "127.0.0.1:50051", *extra])
        assert "configure the local server" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        load_cli.parse_args(["--scale", "tiny", "--ckpt", "x"])
    assert "--scale and --ckpt" in capsys.readouterr().err
    assert load_cli.parse_args(["--device", "cpu", "--scale", "tiny"]).device == "cpu"


def test_profile_dtype_follows_the_device(capsys):
    assert latency.parse_args(["--device", "cpu"]).dtype == "float32"
    assert latency.parse_args(["--device", "cpu", "--dtype", "bfloat16"]).dtype == "bfloat16"
    with pytest.raises(SystemExit):
        latency.parse_args(["--device", "cpu", "--denoise-graphs", "graph"])
    assert "CUDA graphs need --device cuda" in capsys.readouterr().err


def test_scale_checkpoint_is_written_once_in_bf16_with_fp32_memory(tmp_path):
    path = scale_checkpoint("tiny", tmp_path, device="cpu", dtype="bfloat16")
    assert path == tmp_path / "tiny-bfloat16"
    stamp = (path / "model.safetensors").stat().st_mtime_ns
    assert scale_checkpoint("tiny", tmp_path, device="cpu", dtype="bfloat16") == path
    assert (path / "model.safetensors").stat().st_mtime_ns == stamp  # reused, not rewritten
    policy = load(path)
    keep = policy.fp32_names()
    assert policy.dtype == torch.bfloat16 and keep
    assert all(p.dtype == torch.float32 for n, p in policy.named_parameters() if n in keep)
    with pytest.raises(ValueError, match="dtype"):
        scale_checkpoint("tiny", tmp_path, dtype="float16")
    with pytest.raises(KeyError, match="unknown config"):
        scale_checkpoint("huge", tmp_path)

"""How large a fast state one write keeps finite: the evidence for ``MAX_STATE_ABS`` (1e4, the range
of every state the server holds, ``t2mem_sessions.spec``).

For the tiny and the reference memory sizes (one layer; W0 ~ N(0, 0.02^2) as ``init_state``
draws it), a state of magnitude ``m`` everywhere (random signs) is written once
(``t2mem.memory.write``, FP32, the serving path's in-place write) with bindings K, V ~ N(0, 1)
of the model's ``num_tokens`` interface tokens and the initial step multiplier. It prints, per
magnitude, whether the written state is finite and its largest |value|.

    .venv/bin/python loadtest/bench_numbers.py
"""

from __future__ import annotations

from pathlib import Path

import torch

from t2mem import memory
from t2mem.config import get_config

MAGNITUDES = (1.0, 1e2, 1e3, 1e4, 3e4, 1e5, 3e5, 1e6, 3e6, 1e7)


def written_magnitude(config: str, magnitude: float, seed: int = 0) -> float:
    """The largest |value| of one write's result from a state of ``magnitude`` (NaN if any is NaN,
    inf if any is infinite)."""
    mem = get_config(config).memory
    generator = torch.Generator().manual_seed(seed)
    init = memory.init_state(mem.heads, mem.head_dim, mem.hidden, std=mem.init_std, generator=generator)
    signs = init.map(lambda t: torch.where(torch.rand(t.shape, generator=generator) < 0.5, -1.0, 1.0))
    state = signs.map(lambda t: t * magnitude)
    shape = (1, mem.heads, mem.num_tokens, mem.head_dim)
    k = torch.randn(shape, generator=generator)
    v = torch.randn(shape, generator=generator)
    rho = torch.tensor(mem.rho_init)
    with torch.no_grad():
        out, _ = memory.write(state, init, k, v, rho, out=state)
    flat = torch.cat([t.reshape(-1) for t in out])
    if bool(torch.isnan(flat).any()):
        return float("nan")
    return float(flat.abs().max())


def cpu_name() -> str:
    """The CPU's model name, family and model (``/proc/cpuinfo``, as ``lscpu`` shows them)."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        return "unknown CPU"
    name, family, model = (fields.get(k, "?") for k in ("model name", "cpu family", "model"))
    return f"{name} (family {family}, model {model})"


def main() -> None:
    print(f"CPU: {cpu_name()}; torch {torch.__version__}; FP32, one layer")
    for config in ("tiny", "reference"):
        print(f"{config}: |state| before -> largest |state| after one write")
        for magnitude in MAGNITUDES:
            after = written_magnitude(config, magnitude)
            finite = after == after and after != float("inf")
            print(f"  {magnitude:8.0e} -> {after:.4g}  {'finite' if finite else 'NOT finite'}")


if __name__ == "__main__":
    main()

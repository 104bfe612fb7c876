"""memory="off" is pi0.5: held to golden figures made once by openpi's own ``PI0Pytorch(pi05=True)``.

``t2mem/testdata/make_pi05_golden.py`` (run by hand, in a separate environment with openpi's
source and its transformers patch; see its docstring) wrote a tiny random pi0.5 in openpi's
PyTorch layout (``testdata/pi05_golden/openpi/``) and what openpi computed on two batches of
inputs with fixed noise (``golden.safetensors``): its prompt token ids (with and without the
discretized state), the prefix keys and values of every layer, the velocity at tau = 1 and the
actions after 10 Euler steps. Here the checkpoint goes through ``t2mem-import``'s code and the
policy, with memory off, must give the same: tokens exactly, the prefix within 1e-5 and the
velocity and actions within 1e-4 (FP32). The prefix is compared where openpi's pad mask is true:
openpi's padding queries see no key (a uniform softmax over everything), T2Mem's see the valid
keys; neither reaches a valid token.

``t2mem.pi05_golden`` computes the figures (``python -m t2mem.pi05_golden`` prints them).
"""

from __future__ import annotations

import pytest

from t2mem.pi05_golden import GOLDEN_CASES, golden_config, golden_figures, load_golden
from t2mem.testing import torch_threads

PREFIX_TOL = 1e-5
ACTION_TOL = 1e-4


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def golden():
    return load_golden()


@pytest.mark.parametrize("case", GOLDEN_CASES)
def test_memory_off_equals_openpi_pi05(golden, case):
    fig = golden_figures(golden, case)
    assert fig.tokens_equal, f"{case}: prompt token ids differ from openpi's"
    assert fig.prefix_kv <= PREFIX_TOL, f"{case}: prefix K/V max abs diff {fig.prefix_kv:.2e}"
    assert fig.velocity <= ACTION_TOL, f"{case}: velocity at tau=1 max abs diff {fig.velocity:.2e}"
    assert fig.actions <= ACTION_TOL, f"{case}: normalized actions max abs diff {fig.actions:.2e}"
    assert fig.robot_actions <= ACTION_TOL, f"{case}: robot-unit actions max abs diff {fig.robot_actions:.2e}"


def test_the_golden_figures_can_fail(golden):
    """The comparison sees what openpi's pi0.5 is not: the same weights with memory on (the
    interface and proprio keys in the action expert), or the other prompt format, miss it."""
    on = golden_figures(golden, "state", memory="on")
    assert on.tokens_equal and on.prefix_kv <= PREFIX_TOL  # the prefix does not see the memory
    assert on.actions > 10 * ACTION_TOL, on
    swapped = golden_figures(golden, "state", discrete_state_input=False)
    assert not swapped.tokens_equal and swapped.actions > 10 * ACTION_TOL, swapped


def test_the_import_follows_openpis_config(golden):
    """horizon 10 and action dim 8 from config.json, the prompt budget and state format from the
    flags, float64 flow time."""
    cfg = golden_config(golden, discrete_state_input=True)
    assert (cfg.horizon, cfg.action_pad_dim, cfg.action_dim, cfg.proprio_dim) == (10, 8, 6, 7)
    assert cfg.max_prompt_tokens == 48 and cfg.state_in_prompt and cfg.time_embedding_dtype == "float64"


def test_the_deviation_at_import_is_the_added_keys_not_the_read(golden):
    """``python -m t2mem.pi05_deviation``'s figures: T2Mem's context equals act's (checked inside),
    the added keys move the actions, the near-silent read barely does."""
    from t2mem.pi05_deviation import deviations

    full, keys, positions, proprio, gate, written = (d.max_abs for d in deviations(golden, "state", writes=2))
    assert full > 100 * ACTION_TOL and keys > 100 * ACTION_TOL and positions > 100 * ACTION_TOL
    assert 0 < gate < full / 1000 and 0 < written < full and proprio > 0

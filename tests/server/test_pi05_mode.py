"""π0.5 mode and image masks through both front-ends of a real ``t2mem-serve``.

With ``--memory off`` nothing is ever written, so every reply says ``wrote: false`` (Observe, Act
with ``write: true``, their cached repeats), while the steps, the reply cache and the state behave
as with the memory on. An observation's ``image_mask`` (openpi's per-camera mask: False is a
padding camera, not seen by the model) travels over gRPC (``Observation.image_mask``) and HTTP
alike, from the SDK and from the bare protocol.
"""

from __future__ import annotations

import numpy as np
import pytest

from t2mem_client import T2MemClient


@pytest.fixture(scope="module")
def memory_off(serve):
    server = serve("--memory", "off")
    yield server
    server.terminate()


@pytest.fixture(scope="module")
def memory_on(serve):
    server = serve()
    yield server
    server.terminate()


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_memory_off_replies_say_nothing_was_written(memory_off, connect, make_obs, snapshot_state, frontend):
    client = connect(memory_off, frontend)
    ep = f"pi05-{frontend}"
    client.reset(ep)
    before = snapshot_state(client.snapshot(ep)["data"])
    observed = client.observe(ep, 0, make_obs(1))
    acted = client.act(ep, 1, make_obs(2), write=True, noise_seed=3)
    assert (observed["step"], observed["wrote"], observed["replayed"]) == (0, False, False)
    assert (acted["step"], acted["wrote"], acted["replayed"]) == (1, False, False)
    again = client.act(ep, 1, make_obs(2), write=True, noise_seed=3)  # the cached reply, unchanged
    assert (again["wrote"], again["replayed"]) == (False, True)
    np.testing.assert_array_equal(again["actions"], acted["actions"])
    after = client.snapshot(ep)
    assert after["next_step"] == 2  # the steps advance as with the memory on
    state = snapshot_state(after["data"])
    assert state.keys() == before.keys() and all(np.array_equal(state[k], before[k]) for k in state)
    client.end(ep)


def test_memory_off_sdk_sees_wrote_false(memory_off, make_obs):
    with T2MemClient(memory_off.grpc_target, transport="grpc") as policy:
        policy.reset("pi05-sdk")
        assert policy.observe(make_obs(4)).wrote is False
        assert policy.observe(make_obs(5)).wrote is False
        policy.end()


def _masked(obs: dict, wrist: np.ndarray | None = None) -> dict:
    images = dict(obs["images"])
    if wrist is not None:
        images["wrist"] = wrist
    return {**obs, "images": images, "image_mask": {"front": True, "wrist": False}}


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_image_mask_hides_a_camera_over_either_transport(memory_on, connect, make_obs, frontend):
    """A masked camera is not seen: its pixels change nothing; unmasked they do."""
    client = connect(memory_on, frontend)
    obs = make_obs(7)
    other = np.full_like(obs["images"]["wrist"], 200)
    actions = {}
    for name, o in {
        "masked": _masked(obs),
        "masked, other pixels": _masked(obs, other),
        "shown": obs,
        "shown, all true": {**obs, "image_mask": {"front": True, "wrist": True}},
        "shown, other pixels": {**obs, "images": {**obs["images"], "wrist": other}},
    }.items():
        ep = f"mask-{frontend}-{len(actions)}"
        client.reset(ep)
        actions[name] = client.act(ep, 0, o, noise_seed=11)["actions"]
        client.end(ep)
    np.testing.assert_array_equal(actions["masked"], actions["masked, other pixels"])
    np.testing.assert_array_equal(actions["shown"], actions["shown, all true"])
    assert not np.array_equal(actions["masked"], actions["shown"])
    assert not np.array_equal(actions["shown"], actions["shown, other pixels"])


@pytest.mark.parametrize("transport", ["grpc", "http"])
def test_sdk_carries_the_image_mask(memory_on, make_obs, transport):
    obs = make_obs(8)
    other = np.full_like(obs["images"]["wrist"], 17)
    address = memory_on.grpc_target if transport == "grpc" else memory_on.http_url
    out = []
    with T2MemClient(address, transport=transport) as policy:
        for o in (_masked(obs), _masked(obs, other), obs):
            policy.reset()
            out.append(policy.infer(o, write=False, noise_seed=2))
            policy.end()
    np.testing.assert_array_equal(out[0], out[1])
    assert not np.array_equal(out[0], out[2])


@pytest.mark.parametrize("frontend", ["grpc", "http"])
def test_a_bad_image_mask_is_refused_naming_the_camera(memory_on, connect, make_obs, call_error, frontend):
    client = connect(memory_on, frontend)
    ep = f"bad-mask-{frontend}"
    client.reset(ep)
    with pytest.raises(call_error) as err:
        client.act(ep, 0, {**make_obs(9), "image_mask": {"left": False}})
    assert err.value.code == "invalid_argument"
    assert err.value.message.startswith("observation.image_mask: expected cameras ['front', 'wrist']")
    assert client.act(ep, 0, make_obs(9))["step"] == 0  # the refusal changed nothing
    client.end(ep)

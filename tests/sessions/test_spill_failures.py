"""Disk-tier failures on a real file system: a typed error without server paths, logged once per
cause, and every episode stays where it was with its state intact.

The failures are real: the kernel's ENOSPC from ``/dev/full`` (spill files that are symlinks to
it), ENOTDIR from a spill directory replaced by a plain file, ENOENT from a spill file removed
under the store. Works as root (where permission bits would not stop a write).
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import pytest

from t2mem_protos.errors import ErrorCode
from t2mem_sessions import ResourceExhausted, StorageError


def _spill_dir(tmp_path: Path) -> Path:
    (path,) = (tmp_path / "spill").glob("t2mem-spill-*")
    return path


def _no_paths(message: str, tmp_path: Path) -> None:
    assert "/" not in message and str(tmp_path) not in message and "t2mem-spill" not in message, message


def _tiers(store, names):
    return {name: store.tier_of(name).value for name in names}


def _spill_logs(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "t2mem.sessions"]


def _all_equal(read_state, store, name, value) -> bool:
    return all(bool((t == value).all()) for layer in read_state(store, name) for t in layer)


def test_a_full_spill_file_system_refuses_the_move_and_moves_nothing(
    make_store, fill, read_state, tmp_path, caplog
):
    store = make_store(device=1, host=1, disk=4)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)  # a: host, b: device; the next episode pushes a to disk
    spill = _spill_dir(tmp_path)
    for i in range(4):  # the next spill files are the kernel's always-full device
        (spill / f"{i:08d}.state").symlink_to("/dev/full")
    caplog.set_level(logging.ERROR, logger="t2mem.sessions")
    for _ in range(2):
        with pytest.raises(
            ResourceExhausted, match="disk tier: no space left on the spill file system"
        ) as err:
            fill(store, "c", 3.0)
        _no_paths(str(err.value), tmp_path)
        assert "c" not in store
        assert _tiers(store, "ab") == {"a": "host", "b": "device"}
    logs = _spill_logs(caplog)
    assert len(logs) == 1 and "ENOSPC" in logs[0] and str(spill) in logs[0]  # the log has the path
    assert store.stats()["resource_exhausted"]["disk"] == 2
    for link in spill.iterdir():
        link.unlink()
    fill(store, "c", 3.0)  # space again: the same move now works
    assert _tiers(store, "abc") == {"a": "disk", "b": "host", "c": "device"}
    assert _all_equal(read_state, store, "a", 1.0) and _all_equal(read_state, store, "b", 2.0)


def test_an_unusable_spill_directory_is_a_storage_error_and_moves_nothing(
    make_store, fill, read_state, tmp_path, caplog
):
    store = make_store(device=1, host=1, disk=4)
    fill(store, "a", 1.0)
    fill(store, "b", 2.0)
    spill = _spill_dir(tmp_path)
    spill.rmdir()
    spill.write_bytes(b"")  # the directory is now a plain file: nothing can be created in it
    caplog.set_level(logging.ERROR, logger="t2mem.sessions")
    for _ in range(3):
        with pytest.raises(StorageError, match=r"disk tier: spill write failed \(Not a directory\)") as err:
            fill(store, "c", 3.0)
        assert err.value.code is ErrorCode.UNAVAILABLE and err.value.details == {
            "tier": "disk",
            "operation": "spill write",
        }
        _no_paths(str(err.value), tmp_path)
    assert "c" not in store and _tiers(store, "ab") == {"a": "host", "b": "device"}
    logs = _spill_logs(caplog)
    assert len(logs) == 1 and "ENOTDIR" in logs[0]
    assert _all_equal(read_state, store, "a", 1.0)  # a comes back from the host tier, intact
    assert _tiers(store, "ab") == {"a": "device", "b": "host"}
    spill.unlink()
    spill.mkdir()
    fill(store, "c", 3.0)
    assert _tiers(store, "abc") == {"a": "host", "b": "disk", "c": "device"}


def test_a_vanished_spill_file_is_a_storage_error_and_the_episode_stays_on_disk(
    make_store, fill, read_state, init, states_equal, tmp_path, caplog
):
    store = make_store(device=1, host=1, disk=2)
    for i, name in enumerate("abc"):
        fill(store, name, float(i))
    assert _tiers(store, "abc") == {"a": "disk", "b": "host", "c": "device"}
    (spilled,) = _spill_dir(tmp_path).glob("*.state")
    spilled.unlink()
    caplog.set_level(logging.ERROR, logger="t2mem.sessions")
    for _ in range(2):
        with pytest.raises(
            StorageError, match=r"disk tier: spill read failed \(No such file or directory\)"
        ) as err:
            with store.use("a"):
                pass
        _no_paths(str(err.value), tmp_path)
        assert _tiers(store, "abc") == {"a": "disk", "b": "host", "c": "device"}
    assert len(_spill_logs(caplog)) == 1 and "ENOENT" in _spill_logs(caplog)[0]
    assert store.stats()["busy"] == 0
    assert _all_equal(read_state, store, "b", 1.0) and _all_equal(read_state, store, "c", 2.0)
    store.reset("a")  # a reset needs no old state: it works although the file is gone
    assert states_equal(read_state(store, "a"), init)
    fill(store, "d", 4.0)  # the lost file's name is reused without trouble
    assert _all_equal(read_state, store, "d", 4.0)


def test_a_vanished_spill_file_does_not_block_a_restore_or_an_end(make_store, fill, read_state, tmp_path):
    store = make_store(device=1, host=1, disk=2)
    fill(store, "donor", 7.0)
    data = store.export_snapshot("donor")
    store.end("donor")
    for i, name in enumerate("abcd"):
        fill(store, name, float(i))
    assert _tiers(store, "abcd") == {"a": "disk", "b": "disk", "c": "host", "d": "device"}
    for spilled in _spill_dir(tmp_path).glob("*.state"):
        os.remove(spilled)
    store.import_snapshot("a", data)  # replaces the lost state
    assert _all_equal(read_state, store, "a", 7.0)
    store.end("b")  # ends although its file is gone
    assert "b" not in store and store.stats()["episodes"]["disk"] == 1
    for name in "ce":
        fill(store, name, 9.0)  # spills again, into fresh files
    assert _all_equal(read_state, store, "a", 7.0) and _all_equal(read_state, store, "d", 3.0)


def test_the_spill_directory_is_removed_with_the_store(make_store, fill, tmp_path):
    store = make_store(device=1, host=1, disk=2)
    for i, name in enumerate("abc"):
        fill(store, name, float(i))
    spill = _spill_dir(tmp_path)
    store.close()
    assert not spill.exists()
    shutil.rmtree(tmp_path / "spill")


def test_an_unusable_spill_dir_at_start_is_a_typed_error(spec, init, tmp_path):
    from t2mem_sessions import InvalidArgument, SessionStore, StoreConfig

    not_a_dir = tmp_path / "file"
    not_a_dir.write_bytes(b"")
    config = StoreConfig(
        max_sessions=1, host_bytes=3 * spec.nbytes, disk_bytes=2 * spec.nbytes, spill_dir=not_a_dir
    )
    with pytest.raises(
        InvalidArgument, match="spill_dir: expected a directory this process can create files in"
    ):
        SessionStore(spec, init, config)

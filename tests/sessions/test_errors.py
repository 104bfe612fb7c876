"""The session store's errors are the protocol's: each is a subclass of the protocol error class
of its code, so the server sends it as it is (no second table of codes)."""

from __future__ import annotations

import pytest

from t2mem_protos.errors import ERRORS, ErrorCode, T2MemError, error_for
from t2mem_sessions import errors
from t2mem_sessions.errors import SessionError

RAISED = {
    errors.InvalidArgument("step", "an integer >= 0", -1): ErrorCode.INVALID_ARGUMENT,
    errors.NotFound("e"): ErrorCode.NOT_FOUND,
    errors.WrongStep("e", 4, 9): ErrorCode.WRONG_STEP,
    errors.Expired("e", 5.0): ErrorCode.EXPIRED,
    errors.ResourceExhausted("device", 2, 2048, 2, "every slot is busy"): ErrorCode.SESSION_BUDGET,
    errors.SnapshotMismatch([("heads", "2", "3")]): ErrorCode.INVALID_ARGUMENT,
    errors.InvalidSnapshot("integrity", "a sha256 digest", "none"): ErrorCode.INVALID_ARGUMENT,
    errors.StorageError("spill write", "No space left on device"): ErrorCode.UNAVAILABLE,
}


def test_every_session_error_class_is_covered():
    classes = {c for c in vars(errors).values() if isinstance(c, type) and issubclass(c, SessionError)}
    assert classes - {SessionError} == {type(err) for err in RAISED}


@pytest.mark.parametrize("err", list(RAISED), ids=lambda e: type(e).__name__)
def test_a_session_error_is_the_protocol_error_of_its_code(err):
    assert isinstance(err.code, ErrorCode) and err.code is RAISED[err]
    assert isinstance(err, ERRORS[err.code.label]) and isinstance(err, T2MemError)
    assert err.grpc_metadata()[0] == ("t2mem-error-code", RAISED[err].label)
    assert err.http_body()["error"]["code"] == RAISED[err].label


def test_fields_and_expected_steps_reach_the_wire():
    assert errors.InvalidArgument("step", "an integer >= 0", -1).field == "step"
    wrong = errors.WrongStep("e", 4, 9)
    assert wrong.expected == 4 and wrong.got == 9 and ("t2mem-expected-step", "4") in wrong.grpc_metadata()
    mismatch = errors.SnapshotMismatch([("heads", "2", "3")])
    assert mismatch.field == "data" and mismatch.message.startswith("data: snapshot does not match")
    refused = errors.InvalidSnapshot("integrity", "a sha256 digest", "none")
    assert refused.field == "data" and refused.part == "integrity"
    assert refused.message == "data: snapshot refused: integrity: expected a sha256 digest, got none"


def test_an_unknown_code_is_internal_never_a_string():
    err = error_for("brand_new", "m")
    assert type(err) is T2MemError and err.code is ErrorCode.INTERNAL
    assert err.http_body()["error"]["code"] == "internal"

"""The T2Mem client SDK: ``T2MemClient(address).act(obs)`` from any robot loop (no torch).

    from t2mem_client import T2MemClient

    with T2MemClient("127.0.0.1:50051", transport="grpc") as policy:
        policy.reset(prompt="lift the cup hiding the red cube")
        policy.observe_demo(prefix_frames)
        action = policy.act(obs)                       # float32 [action_dim], one per control step

Modules: ``sdk`` (the client, its background write lane and latency-hiding replans),
``schedule`` (when to replan and write), ``control`` (a real-time control clock and its late-tick
report), ``transports`` (gRPC, HTTP, TLS), ``errors`` (the protocol's exceptions), ``retry``,
``rollout`` (``run_episode`` and the ``t2mem-rollout`` CLI), ``local_server``, ``video``;
``t2mem_client.tasks``: the MuJoCo memory tasks (needs the ``sim`` extra). The wire codec, the call
table and the reply types are the protocol's (``protos``), shared with the server.
"""

from t2mem_client.errors import (
    DeadlineExceeded,
    EpisodeExpired,
    EpisodeNotFound,
    InternalError,
    InvalidArgument,
    OutOfRange,
    Overloaded,
    PayloadTooLarge,
    SessionBudgetExhausted,
    StateUnusable,
    T2MemError,
    Unauthenticated,
    Unavailable,
    UnsupportedMediaType,
    WrongStep,
)
from t2mem_client.retry import RetryPolicy
from t2mem_client.rollout import EpisodeResult, run_episode
from t2mem_client.schedule import Horizons, WriteSchedule
from t2mem_client.sdk import CallRecord, T2MemClient
from t2mem_protos.messages import Metadata

__all__ = [
    "CallRecord",
    "DeadlineExceeded",
    "EpisodeExpired",
    "EpisodeNotFound",
    "EpisodeResult",
    "Horizons",
    "InternalError",
    "InvalidArgument",
    "Metadata",
    "OutOfRange",
    "Overloaded",
    "PayloadTooLarge",
    "RetryPolicy",
    "SessionBudgetExhausted",
    "StateUnusable",
    "T2MemClient",
    "T2MemError",
    "Unauthenticated",
    "Unavailable",
    "UnsupportedMediaType",
    "WriteSchedule",
    "WrongStep",
    "run_episode",
]

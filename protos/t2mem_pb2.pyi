from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ...) -> None: ...

class Observation(_message.Message):
    __slots__ = ("images", "state", "prompt", "image_mask")
    class ImagesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    class ImageMaskEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: bool
        def __init__(self, key: _Optional[str] = ..., value: _Optional[bool] = ...) -> None: ...
    IMAGES_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    PROMPT_FIELD_NUMBER: _ClassVar[int]
    IMAGE_MASK_FIELD_NUMBER: _ClassVar[int]
    images: _containers.MessageMap[str, Tensor]
    state: Tensor
    prompt: str
    image_mask: _containers.ScalarMap[str, bool]
    def __init__(self, images: _Optional[_Mapping[str, Tensor]] = ..., state: _Optional[_Union[Tensor, _Mapping]] = ..., prompt: _Optional[str] = ..., image_mask: _Optional[_Mapping[str, bool]] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("queue_ms", "decode_ms", "prepare_ms", "prefix_ms", "interface_ms", "denoise_ms", "write_ms", "total_ms")
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPARE_MS_FIELD_NUMBER: _ClassVar[int]
    PREFIX_MS_FIELD_NUMBER: _ClassVar[int]
    INTERFACE_MS_FIELD_NUMBER: _ClassVar[int]
    DENOISE_MS_FIELD_NUMBER: _ClassVar[int]
    WRITE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    queue_ms: float
    decode_ms: float
    prepare_ms: float
    prefix_ms: float
    interface_ms: float
    denoise_ms: float
    write_ms: float
    total_ms: float
    def __init__(self, queue_ms: _Optional[float] = ..., decode_ms: _Optional[float] = ..., prepare_ms: _Optional[float] = ..., prefix_ms: _Optional[float] = ..., interface_ms: _Optional[float] = ..., denoise_ms: _Optional[float] = ..., write_ms: _Optional[float] = ..., total_ms: _Optional[float] = ...) -> None: ...

class MetadataRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CameraSpec(_message.Message):
    __slots__ = ("name", "height", "width", "channels", "dtype")
    NAME_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    CHANNELS_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    height: int
    width: int
    channels: int
    dtype: str
    def __init__(self, name: _Optional[str] = ..., height: _Optional[int] = ..., width: _Optional[int] = ..., channels: _Optional[int] = ..., dtype: _Optional[str] = ...) -> None: ...

class SessionBudget(_message.Message):
    __slots__ = ("device_sessions", "host_sessions", "disk_sessions", "idle_ttl_s")
    DEVICE_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    HOST_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    DISK_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    IDLE_TTL_S_FIELD_NUMBER: _ClassVar[int]
    device_sessions: int
    host_sessions: int
    disk_sessions: int
    idle_ttl_s: float
    def __init__(self, device_sessions: _Optional[int] = ..., host_sessions: _Optional[int] = ..., disk_sessions: _Optional[int] = ..., idle_ttl_s: _Optional[float] = ...) -> None: ...

class MetadataResponse(_message.Message):
    __slots__ = ("protocol_version", "server_version", "model_name", "model_fingerprint", "cameras", "proprio_dim", "action_dim", "prediction_horizon", "execution_horizon", "write_stride", "max_prompt_tokens", "state_bytes", "session_budget", "max_batch", "max_request_bytes", "max_restore_bytes", "max_episode_id_length", "action_pad_dim", "write_plan", "timings")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    SERVER_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    MODEL_FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    CAMERAS_FIELD_NUMBER: _ClassVar[int]
    PROPRIO_DIM_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    PREDICTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    EXECUTION_HORIZON_FIELD_NUMBER: _ClassVar[int]
    WRITE_STRIDE_FIELD_NUMBER: _ClassVar[int]
    MAX_PROMPT_TOKENS_FIELD_NUMBER: _ClassVar[int]
    STATE_BYTES_FIELD_NUMBER: _ClassVar[int]
    SESSION_BUDGET_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_REQUEST_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_RESTORE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_EPISODE_ID_LENGTH_FIELD_NUMBER: _ClassVar[int]
    ACTION_PAD_DIM_FIELD_NUMBER: _ClassVar[int]
    WRITE_PLAN_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    server_version: str
    model_name: str
    model_fingerprint: str
    cameras: _containers.RepeatedCompositeFieldContainer[CameraSpec]
    proprio_dim: int
    action_dim: int
    prediction_horizon: int
    execution_horizon: int
    write_stride: int
    max_prompt_tokens: int
    state_bytes: int
    session_budget: SessionBudget
    max_batch: int
    max_request_bytes: int
    max_restore_bytes: int
    max_episode_id_length: int
    action_pad_dim: int
    write_plan: WritePlan
    timings: Timings
    def __init__(self, protocol_version: _Optional[int] = ..., server_version: _Optional[str] = ..., model_name: _Optional[str] = ..., model_fingerprint: _Optional[str] = ..., cameras: _Optional[_Iterable[_Union[CameraSpec, _Mapping]]] = ..., proprio_dim: _Optional[int] = ..., action_dim: _Optional[int] = ..., prediction_horizon: _Optional[int] = ..., execution_horizon: _Optional[int] = ..., write_stride: _Optional[int] = ..., max_prompt_tokens: _Optional[int] = ..., state_bytes: _Optional[int] = ..., session_budget: _Optional[_Union[SessionBudget, _Mapping]] = ..., max_batch: _Optional[int] = ..., max_request_bytes: _Optional[int] = ..., max_restore_bytes: _Optional[int] = ..., max_episode_id_length: _Optional[int] = ..., action_pad_dim: _Optional[int] = ..., write_plan: _Optional[_Union[WritePlan, _Mapping]] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class WritePlan(_message.Message):
    __slots__ = ("mode", "ranges", "measured", "reason", "cpu", "isa", "kernel", "threads")
    MODE_FIELD_NUMBER: _ClassVar[int]
    RANGES_FIELD_NUMBER: _ClassVar[int]
    MEASURED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    CPU_FIELD_NUMBER: _ClassVar[int]
    ISA_FIELD_NUMBER: _ClassVar[int]
    KERNEL_FIELD_NUMBER: _ClassVar[int]
    THREADS_FIELD_NUMBER: _ClassVar[int]
    mode: str
    ranges: _containers.RepeatedCompositeFieldContainer[WriteRange]
    measured: _containers.RepeatedCompositeFieldContainer[WriteTiming]
    reason: str
    cpu: str
    isa: str
    kernel: str
    threads: int
    def __init__(self, mode: _Optional[str] = ..., ranges: _Optional[_Iterable[_Union[WriteRange, _Mapping]]] = ..., measured: _Optional[_Iterable[_Union[WriteTiming, _Mapping]]] = ..., reason: _Optional[str] = ..., cpu: _Optional[str] = ..., isa: _Optional[str] = ..., kernel: _Optional[str] = ..., threads: _Optional[int] = ...) -> None: ...

class WriteRange(_message.Message):
    __slots__ = ("min_batch", "max_batch", "path")
    MIN_BATCH_FIELD_NUMBER: _ClassVar[int]
    MAX_BATCH_FIELD_NUMBER: _ClassVar[int]
    PATH_FIELD_NUMBER: _ClassVar[int]
    min_batch: int
    max_batch: int
    path: str
    def __init__(self, min_batch: _Optional[int] = ..., max_batch: _Optional[int] = ..., path: _Optional[str] = ...) -> None: ...

class WriteTiming(_message.Message):
    __slots__ = ("batch", "fused_ms", "torch_ms")
    BATCH_FIELD_NUMBER: _ClassVar[int]
    FUSED_MS_FIELD_NUMBER: _ClassVar[int]
    TORCH_MS_FIELD_NUMBER: _ClassVar[int]
    batch: int
    fused_ms: float
    torch_ms: float
    def __init__(self, batch: _Optional[int] = ..., fused_ms: _Optional[float] = ..., torch_ms: _Optional[float] = ...) -> None: ...

class ResetRequest(_message.Message):
    __slots__ = ("episode_id", "disable_writes", "keep_step")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    DISABLE_WRITES_FIELD_NUMBER: _ClassVar[int]
    KEEP_STEP_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    disable_writes: bool
    keep_step: bool
    def __init__(self, episode_id: _Optional[str] = ..., disable_writes: _Optional[bool] = ..., keep_step: _Optional[bool] = ...) -> None: ...

class ResetResponse(_message.Message):
    __slots__ = ("episode_id", "next_step", "writes_enabled", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    NEXT_STEP_FIELD_NUMBER: _ClassVar[int]
    WRITES_ENABLED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    next_step: int
    writes_enabled: bool
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., next_step: _Optional[int] = ..., writes_enabled: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class ObserveRequest(_message.Message):
    __slots__ = ("episode_id", "step", "observation")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    observation: Observation
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ...) -> None: ...

class ObserveResponse(_message.Message):
    __slots__ = ("episode_id", "step", "wrote", "replayed", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    WROTE_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    wrote: bool
    replayed: bool
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ..., wrote: _Optional[bool] = ..., replayed: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class ActRequest(_message.Message):
    __slots__ = ("episode_id", "step", "observation", "write", "noise_seed")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    WRITE_FIELD_NUMBER: _ClassVar[int]
    NOISE_SEED_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    observation: Observation
    write: bool
    noise_seed: int
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ..., observation: _Optional[_Union[Observation, _Mapping]] = ..., write: _Optional[bool] = ..., noise_seed: _Optional[int] = ...) -> None: ...

class ActResponse(_message.Message):
    __slots__ = ("episode_id", "step", "actions", "wrote", "replayed", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    WROTE_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    step: int
    actions: Tensor
    wrote: bool
    replayed: bool
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., step: _Optional[int] = ..., actions: _Optional[_Union[Tensor, _Mapping]] = ..., wrote: _Optional[bool] = ..., replayed: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class EndRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class EndResponse(_message.Message):
    __slots__ = ("episode_id", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class SnapshotRequest(_message.Message):
    __slots__ = ("episode_id",)
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    def __init__(self, episode_id: _Optional[str] = ...) -> None: ...

class SnapshotResponse(_message.Message):
    __slots__ = ("episode_id", "data", "next_step", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    NEXT_STEP_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    data: bytes
    next_step: int
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., data: _Optional[bytes] = ..., next_step: _Optional[int] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class RestoreRequest(_message.Message):
    __slots__ = ("episode_id", "data", "keep_step")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    KEEP_STEP_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    data: bytes
    keep_step: bool
    def __init__(self, episode_id: _Optional[str] = ..., data: _Optional[bytes] = ..., keep_step: _Optional[bool] = ...) -> None: ...

class RestoreResponse(_message.Message):
    __slots__ = ("episode_id", "next_step", "writes_enabled", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    NEXT_STEP_FIELD_NUMBER: _ClassVar[int]
    WRITES_ENABLED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    next_step: int
    writes_enabled: bool
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., next_step: _Optional[int] = ..., writes_enabled: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class SetWritesRequest(_message.Message):
    __slots__ = ("episode_id", "enabled")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    enabled: bool
    def __init__(self, episode_id: _Optional[str] = ..., enabled: _Optional[bool] = ...) -> None: ...

class SetWritesResponse(_message.Message):
    __slots__ = ("episode_id", "enabled", "timings")
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    ENABLED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    enabled: bool
    timings: Timings
    def __init__(self, episode_id: _Optional[str] = ..., enabled: _Optional[bool] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

from services.proto_gen.decadqn.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FieldSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape", "low", "high")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    LOW_FIELD_NUMBER: _ClassVar[int]
    HIGH_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    low: float
    high: float
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., low: _Optional[float] = ..., high: _Optional[float] = ...) -> None: ...

class TableSpec(_message.Message):
    __slots__ = ("fields",)
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.RepeatedCompositeFieldContainer[FieldSpec]
    def __init__(self, fields: _Optional[_Iterable[_Union[FieldSpec, _Mapping]]] = ...) -> None: ...

class InsertRequest(_message.Message):
    __slots__ = ("table", "fields", "spec", "timeout_ms", "writer_id", "sequence_number")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
    TABLE_FIELD_NUMBER: _ClassVar[int]
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    WRITER_ID_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    table: str
    fields: _containers.MessageMap[str, _tensor_pb2.Tensor]
    spec: TableSpec
    timeout_ms: int
    writer_id: str
    sequence_number: int
    def __init__(self, table: _Optional[str] = ..., fields: _Optional[_Mapping[str, _tensor_pb2.Tensor]] = ..., spec: _Optional[_Union[TableSpec, _Mapping]] = ..., timeout_ms: _Optional[int] = ..., writer_id: _Optional[str] = ..., sequence_number: _Optional[int] = ...) -> None: ...

class InsertResponse(_message.Message):
    __slots__ = ("first_key", "count", "table_size", "duplicate", "durable_number", "server_id")
    FIRST_KEY_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    TABLE_SIZE_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    DURABLE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    first_key: int
    count: int
    table_size: int
    duplicate: bool
    durable_number: int
    server_id: str
    def __init__(self, first_key: _Optional[int] = ..., count: _Optional[int] = ..., table_size: _Optional[int] = ..., duplicate: _Optional[bool] = ..., durable_number: _Optional[int] = ..., server_id: _Optional[str] = ...) -> None: ...

class SampleRequest(_message.Message):
    __slots__ = ("table", "batch_size", "num_batches", "timeout_ms", "expect_server_id")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    NUM_BATCHES_FIELD_NUMBER: _ClassVar[int]
    TIMEOUT_MS_FIELD_NUMBER: _ClassVar[int]
    EXPECT_SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    table: str
    batch_size: int
    num_batches: int
    timeout_ms: int
    expect_server_id: str
    def __init__(self, table: _Optional[str] = ..., batch_size: _Optional[int] = ..., num_batches: _Optional[int] = ..., timeout_ms: _Optional[int] = ..., expect_server_id: _Optional[str] = ...) -> None: ...

class SampleResponse(_message.Message):
    __slots__ = ("fields", "keys", "table_size")
    class FieldsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _tensor_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
    FIELDS_FIELD_NUMBER: _ClassVar[int]
    KEYS_FIELD_NUMBER: _ClassVar[int]
    TABLE_SIZE_FIELD_NUMBER: _ClassVar[int]
    fields: _containers.MessageMap[str, _tensor_pb2.Tensor]
    keys: _containers.RepeatedScalarFieldContainer[int]
    table_size: int
    def __init__(self, fields: _Optional[_Mapping[str, _tensor_pb2.Tensor]] = ..., keys: _Optional[_Iterable[int]] = ..., table_size: _Optional[int] = ...) -> None: ...

class RateLimiterInfo(_message.Message):
    __slots__ = ("min_size", "samples_per_insert", "error_buffer", "cursor", "min_diff", "max_diff", "insert_blocked_seconds", "sample_blocked_seconds", "insert_waiting", "sample_waiting")
    MIN_SIZE_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_PER_INSERT_FIELD_NUMBER: _ClassVar[int]
    ERROR_BUFFER_FIELD_NUMBER: _ClassVar[int]
    CURSOR_FIELD_NUMBER: _ClassVar[int]
    MIN_DIFF_FIELD_NUMBER: _ClassVar[int]
    MAX_DIFF_FIELD_NUMBER: _ClassVar[int]
    INSERT_BLOCKED_SECONDS_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_BLOCKED_SECONDS_FIELD_NUMBER: _ClassVar[int]
    INSERT_WAITING_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_WAITING_FIELD_NUMBER: _ClassVar[int]
    min_size: int
    samples_per_insert: float
    error_buffer: float
    cursor: float
    min_diff: float
    max_diff: float
    insert_blocked_seconds: float
    sample_blocked_seconds: float
    insert_waiting: int
    sample_waiting: int
    def __init__(self, min_size: _Optional[int] = ..., samples_per_insert: _Optional[float] = ..., error_buffer: _Optional[float] = ..., cursor: _Optional[float] = ..., min_diff: _Optional[float] = ..., max_diff: _Optional[float] = ..., insert_blocked_seconds: _Optional[float] = ..., sample_blocked_seconds: _Optional[float] = ..., insert_waiting: _Optional[int] = ..., sample_waiting: _Optional[int] = ...) -> None: ...

class TableInfo(_message.Message):
    __slots__ = ("name", "max_size", "size", "inserts", "samples", "inserted_bytes", "sampled_bytes", "spec", "rate_limiter", "checkpoints", "last_checkpoint_path", "first_key", "server_id", "writer", "writers", "writer_gaps", "prefix_sequences", "durable_inserts", "last_checkpoint_unix", "checkpoint_error", "checkpoint_failures")
    NAME_FIELD_NUMBER: _ClassVar[int]
    MAX_SIZE_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    INSERTS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    INSERTED_BYTES_FIELD_NUMBER: _ClassVar[int]
    SAMPLED_BYTES_FIELD_NUMBER: _ClassVar[int]
    SPEC_FIELD_NUMBER: _ClassVar[int]
    RATE_LIMITER_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINTS_FIELD_NUMBER: _ClassVar[int]
    LAST_CHECKPOINT_PATH_FIELD_NUMBER: _ClassVar[int]
    FIRST_KEY_FIELD_NUMBER: _ClassVar[int]
    SERVER_ID_FIELD_NUMBER: _ClassVar[int]
    WRITER_FIELD_NUMBER: _ClassVar[int]
    WRITERS_FIELD_NUMBER: _ClassVar[int]
    WRITER_GAPS_FIELD_NUMBER: _ClassVar[int]
    PREFIX_SEQUENCES_FIELD_NUMBER: _ClassVar[int]
    DURABLE_INSERTS_FIELD_NUMBER: _ClassVar[int]
    LAST_CHECKPOINT_UNIX_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_ERROR_FIELD_NUMBER: _ClassVar[int]
    CHECKPOINT_FAILURES_FIELD_NUMBER: _ClassVar[int]
    name: str
    max_size: int
    size: int
    inserts: int
    samples: int
    inserted_bytes: int
    sampled_bytes: int
    spec: TableSpec
    rate_limiter: RateLimiterInfo
    checkpoints: int
    last_checkpoint_path: str
    first_key: int
    server_id: str
    writer: WriterInfo
    writers: int
    writer_gaps: int
    prefix_sequences: int
    durable_inserts: int
    last_checkpoint_unix: float
    checkpoint_error: str
    checkpoint_failures: int
    def __init__(self, name: _Optional[str] = ..., max_size: _Optional[int] = ..., size: _Optional[int] = ..., inserts: _Optional[int] = ..., samples: _Optional[int] = ..., inserted_bytes: _Optional[int] = ..., sampled_bytes: _Optional[int] = ..., spec: _Optional[_Union[TableSpec, _Mapping]] = ..., rate_limiter: _Optional[_Union[RateLimiterInfo, _Mapping]] = ..., checkpoints: _Optional[int] = ..., last_checkpoint_path: _Optional[str] = ..., first_key: _Optional[int] = ..., server_id: _Optional[str] = ..., writer: _Optional[_Union[WriterInfo, _Mapping]] = ..., writers: _Optional[int] = ..., writer_gaps: _Optional[int] = ..., prefix_sequences: _Optional[int] = ..., durable_inserts: _Optional[int] = ..., last_checkpoint_unix: _Optional[float] = ..., checkpoint_error: _Optional[str] = ..., checkpoint_failures: _Optional[int] = ...) -> None: ...

class WriterInfo(_message.Message):
    __slots__ = ("writer_id", "requests", "sequences", "highest", "floor", "durable_number", "gaps")
    WRITER_ID_FIELD_NUMBER: _ClassVar[int]
    REQUESTS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCES_FIELD_NUMBER: _ClassVar[int]
    HIGHEST_FIELD_NUMBER: _ClassVar[int]
    FLOOR_FIELD_NUMBER: _ClassVar[int]
    DURABLE_NUMBER_FIELD_NUMBER: _ClassVar[int]
    GAPS_FIELD_NUMBER: _ClassVar[int]
    writer_id: str
    requests: int
    sequences: int
    highest: int
    floor: int
    durable_number: int
    gaps: int
    def __init__(self, writer_id: _Optional[str] = ..., requests: _Optional[int] = ..., sequences: _Optional[int] = ..., highest: _Optional[int] = ..., floor: _Optional[int] = ..., durable_number: _Optional[int] = ..., gaps: _Optional[int] = ...) -> None: ...

class InfoRequest(_message.Message):
    __slots__ = ("table", "writer_id", "writer_prefix", "fence_writer_prefixes")
    TABLE_FIELD_NUMBER: _ClassVar[int]
    WRITER_ID_FIELD_NUMBER: _ClassVar[int]
    WRITER_PREFIX_FIELD_NUMBER: _ClassVar[int]
    FENCE_WRITER_PREFIXES_FIELD_NUMBER: _ClassVar[int]
    table: str
    writer_id: str
    writer_prefix: str
    fence_writer_prefixes: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, table: _Optional[str] = ..., writer_id: _Optional[str] = ..., writer_prefix: _Optional[str] = ..., fence_writer_prefixes: _Optional[_Iterable[str]] = ...) -> None: ...

class InfoResponse(_message.Message):
    __slots__ = ("tables",)
    TABLES_FIELD_NUMBER: _ClassVar[int]
    tables: _containers.RepeatedCompositeFieldContainer[TableInfo]
    def __init__(self, tables: _Optional[_Iterable[_Union[TableInfo, _Mapping]]] = ...) -> None: ...

class CheckpointRequest(_message.Message):
    __slots__ = ("table",)
    TABLE_FIELD_NUMBER: _ClassVar[int]
    table: str
    def __init__(self, table: _Optional[str] = ...) -> None: ...

class CheckpointResponse(_message.Message):
    __slots__ = ("tables",)
    TABLES_FIELD_NUMBER: _ClassVar[int]
    tables: _containers.RepeatedCompositeFieldContainer[TableInfo]
    def __init__(self, tables: _Optional[_Iterable[_Union[TableInfo, _Mapping]]] = ...) -> None: ...

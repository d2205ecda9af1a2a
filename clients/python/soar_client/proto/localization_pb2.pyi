from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LocalizationStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LOCALIZATION_STATUS_UNSPECIFIED: _ClassVar[LocalizationStatus]
    LOCALIZATION_STATUS_LOCALIZED: _ClassVar[LocalizationStatus]
    LOCALIZATION_STATUS_UNCERTAIN: _ClassVar[LocalizationStatus]
    LOCALIZATION_STATUS_FAILED: _ClassVar[LocalizationStatus]

class LocalizationMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    LOCALIZATION_MODE_UNSPECIFIED: _ClassVar[LocalizationMode]
    LOCALIZATION_MODE_GLOBAL: _ClassVar[LocalizationMode]
    LOCALIZATION_MODE_TRACKING: _ClassVar[LocalizationMode]

class GravitySource(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    GRAVITY_SOURCE_UNSPECIFIED: _ClassVar[GravitySource]
    GRAVITY_SOURCE_REQUEST: _ClassVar[GravitySource]
    GRAVITY_SOURCE_SCAN: _ClassVar[GravitySource]
    GRAVITY_SOURCE_NONE: _ClassVar[GravitySource]
    GRAVITY_SOURCE_REQUEST_CORRECTED: _ClassVar[GravitySource]
LOCALIZATION_STATUS_UNSPECIFIED: LocalizationStatus
LOCALIZATION_STATUS_LOCALIZED: LocalizationStatus
LOCALIZATION_STATUS_UNCERTAIN: LocalizationStatus
LOCALIZATION_STATUS_FAILED: LocalizationStatus
LOCALIZATION_MODE_UNSPECIFIED: LocalizationMode
LOCALIZATION_MODE_GLOBAL: LocalizationMode
LOCALIZATION_MODE_TRACKING: LocalizationMode
GRAVITY_SOURCE_UNSPECIFIED: GravitySource
GRAVITY_SOURCE_REQUEST: GravitySource
GRAVITY_SOURCE_SCAN: GravitySource
GRAVITY_SOURCE_NONE: GravitySource
GRAVITY_SOURCE_REQUEST_CORRECTED: GravitySource

class Scan(_message.Message):
    __slots__ = ("payload", "content_type")
    PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    CONTENT_TYPE_FIELD_NUMBER: _ClassVar[int]
    payload: bytes
    content_type: str
    def __init__(self, payload: _Optional[bytes] = ..., content_type: _Optional[str] = ...) -> None: ...

class LocalizeRequest(_message.Message):
    __slots__ = ("map_id", "request_id", "scan", "map_version", "gravity", "pose_prior", "motion")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    SCAN_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    POSE_PRIOR_FIELD_NUMBER: _ClassVar[int]
    MOTION_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    request_id: str
    scan: Scan
    map_version: str
    gravity: Gravity
    pose_prior: PosePrior
    motion: SweepMotion
    def __init__(self, map_id: _Optional[str] = ..., request_id: _Optional[str] = ..., scan: _Optional[_Union[Scan, _Mapping]] = ..., map_version: _Optional[str] = ..., gravity: _Optional[_Union[Gravity, _Mapping]] = ..., pose_prior: _Optional[_Union[PosePrior, _Mapping]] = ..., motion: _Optional[_Union[SweepMotion, _Mapping]] = ...) -> None: ...

class Gravity(_message.Message):
    __slots__ = ("down_x", "down_y", "down_z", "sigma_deg")
    DOWN_X_FIELD_NUMBER: _ClassVar[int]
    DOWN_Y_FIELD_NUMBER: _ClassVar[int]
    DOWN_Z_FIELD_NUMBER: _ClassVar[int]
    SIGMA_DEG_FIELD_NUMBER: _ClassVar[int]
    down_x: float
    down_y: float
    down_z: float
    sigma_deg: float
    def __init__(self, down_x: _Optional[float] = ..., down_y: _Optional[float] = ..., down_z: _Optional[float] = ..., sigma_deg: _Optional[float] = ...) -> None: ...

class PosePrior(_message.Message):
    __slots__ = ("x", "y", "z", "sigma_m", "yaw_deg", "yaw_sigma_deg")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    SIGMA_M_FIELD_NUMBER: _ClassVar[int]
    YAW_DEG_FIELD_NUMBER: _ClassVar[int]
    YAW_SIGMA_DEG_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    sigma_m: float
    yaw_deg: float
    yaw_sigma_deg: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., sigma_m: _Optional[float] = ..., yaw_deg: _Optional[float] = ..., yaw_sigma_deg: _Optional[float] = ...) -> None: ...

class SweepMotion(_message.Message):
    __slots__ = ("angular_x", "angular_y", "angular_z", "velocity_x", "velocity_y", "velocity_z")
    ANGULAR_X_FIELD_NUMBER: _ClassVar[int]
    ANGULAR_Y_FIELD_NUMBER: _ClassVar[int]
    ANGULAR_Z_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_X_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_Y_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_Z_FIELD_NUMBER: _ClassVar[int]
    angular_x: float
    angular_y: float
    angular_z: float
    velocity_x: float
    velocity_y: float
    velocity_z: float
    def __init__(self, angular_x: _Optional[float] = ..., angular_y: _Optional[float] = ..., angular_z: _Optional[float] = ..., velocity_x: _Optional[float] = ..., velocity_y: _Optional[float] = ..., velocity_z: _Optional[float] = ...) -> None: ...

class LocalizeResponse(_message.Message):
    __slots__ = ("result",)
    RESULT_FIELD_NUMBER: _ClassVar[int]
    result: LocalizeResult
    def __init__(self, result: _Optional[_Union[LocalizeResult, _Mapping]] = ...) -> None: ...

class LocalizeStreamRequest(_message.Message):
    __slots__ = ("map_id", "request_id", "scan", "map_version", "gravity", "pose_prior", "motion")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    SCAN_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_FIELD_NUMBER: _ClassVar[int]
    POSE_PRIOR_FIELD_NUMBER: _ClassVar[int]
    MOTION_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    request_id: str
    scan: Scan
    map_version: str
    gravity: Gravity
    pose_prior: PosePrior
    motion: SweepMotion
    def __init__(self, map_id: _Optional[str] = ..., request_id: _Optional[str] = ..., scan: _Optional[_Union[Scan, _Mapping]] = ..., map_version: _Optional[str] = ..., gravity: _Optional[_Union[Gravity, _Mapping]] = ..., pose_prior: _Optional[_Union[PosePrior, _Mapping]] = ..., motion: _Optional[_Union[SweepMotion, _Mapping]] = ...) -> None: ...

class LocalizeStreamResponse(_message.Message):
    __slots__ = ("request_id", "result", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    result: LocalizeResult
    error: Error
    def __init__(self, request_id: _Optional[str] = ..., result: _Optional[_Union[LocalizeResult, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class Pose(_message.Message):
    __slots__ = ("tx", "ty", "tz", "qw", "qx", "qy", "qz", "matrix")
    TX_FIELD_NUMBER: _ClassVar[int]
    TY_FIELD_NUMBER: _ClassVar[int]
    TZ_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    tx: float
    ty: float
    tz: float
    qw: float
    qx: float
    qy: float
    qz: float
    matrix: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, tx: _Optional[float] = ..., ty: _Optional[float] = ..., tz: _Optional[float] = ..., qw: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ..., matrix: _Optional[_Iterable[float]] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("decode_ms", "preprocess_ms", "inference_ms", "solver_ms", "queue_ms", "total_ms", "deskew_ms", "refine_ms", "prepare_ms")
    DECODE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_MS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    SOLVER_MS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_MS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_MS_FIELD_NUMBER: _ClassVar[int]
    DESKEW_MS_FIELD_NUMBER: _ClassVar[int]
    REFINE_MS_FIELD_NUMBER: _ClassVar[int]
    PREPARE_MS_FIELD_NUMBER: _ClassVar[int]
    decode_ms: float
    preprocess_ms: float
    inference_ms: float
    solver_ms: float
    queue_ms: float
    total_ms: float
    deskew_ms: float
    refine_ms: float
    prepare_ms: float
    def __init__(self, decode_ms: _Optional[float] = ..., preprocess_ms: _Optional[float] = ..., inference_ms: _Optional[float] = ..., solver_ms: _Optional[float] = ..., queue_ms: _Optional[float] = ..., total_ms: _Optional[float] = ..., deskew_ms: _Optional[float] = ..., refine_ms: _Optional[float] = ..., prepare_ms: _Optional[float] = ...) -> None: ...

class LocalizeResult(_message.Message):
    __slots__ = ("request_id", "map_id", "map_version", "success", "pose", "num_points", "num_correspondences", "num_inliers", "inlier_ratio", "confidence", "timings", "gravity_source", "status", "mode", "deskewed", "points_dropped")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_VERSION_FIELD_NUMBER: _ClassVar[int]
    SUCCESS_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    NUM_CORRESPONDENCES_FIELD_NUMBER: _ClassVar[int]
    NUM_INLIERS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RATIO_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    GRAVITY_SOURCE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    DESKEWED_FIELD_NUMBER: _ClassVar[int]
    POINTS_DROPPED_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    map_id: str
    map_version: str
    success: bool
    pose: Pose
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float
    timings: Timings
    gravity_source: GravitySource
    status: LocalizationStatus
    mode: LocalizationMode
    deskewed: bool
    points_dropped: int
    def __init__(self, request_id: _Optional[str] = ..., map_id: _Optional[str] = ..., map_version: _Optional[str] = ..., success: _Optional[bool] = ..., pose: _Optional[_Union[Pose, _Mapping]] = ..., num_points: _Optional[int] = ..., num_correspondences: _Optional[int] = ..., num_inliers: _Optional[int] = ..., inlier_ratio: _Optional[float] = ..., confidence: _Optional[float] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ..., gravity_source: _Optional[_Union[GravitySource, str]] = ..., status: _Optional[_Union[LocalizationStatus, str]] = ..., mode: _Optional[_Union[LocalizationMode, str]] = ..., deskewed: _Optional[bool] = ..., points_dropped: _Optional[int] = ...) -> None: ...

class ListMapsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListMapsResponse(_message.Message):
    __slots__ = ("maps",)
    MAPS_FIELD_NUMBER: _ClassVar[int]
    maps: _containers.RepeatedCompositeFieldContainer[MapInfo]
    def __init__(self, maps: _Optional[_Iterable[_Union[MapInfo, _Mapping]]] = ...) -> None: ...

class GetMapRequest(_message.Message):
    __slots__ = ("map_id",)
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    def __init__(self, map_id: _Optional[str] = ...) -> None: ...

class GetMapResponse(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: MapInfo
    def __init__(self, map: _Optional[_Union[MapInfo, _Mapping]] = ...) -> None: ...

class MapInfo(_message.Message):
    __slots__ = ("map_id", "version", "versions", "loaded", "ready", "voxel_size_m", "min_range_m", "max_range_m", "model_config", "model_bytes", "metrics", "min_points", "max_points", "confidence_threshold", "tiles")
    class MetricsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    VERSIONS_FIELD_NUMBER: _ClassVar[int]
    LOADED_FIELD_NUMBER: _ClassVar[int]
    READY_FIELD_NUMBER: _ClassVar[int]
    VOXEL_SIZE_M_FIELD_NUMBER: _ClassVar[int]
    MIN_RANGE_M_FIELD_NUMBER: _ClassVar[int]
    MAX_RANGE_M_FIELD_NUMBER: _ClassVar[int]
    MODEL_CONFIG_FIELD_NUMBER: _ClassVar[int]
    MODEL_BYTES_FIELD_NUMBER: _ClassVar[int]
    METRICS_FIELD_NUMBER: _ClassVar[int]
    MIN_POINTS_FIELD_NUMBER: _ClassVar[int]
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    CONFIDENCE_THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    TILES_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    version: str
    versions: _containers.RepeatedScalarFieldContainer[str]
    loaded: bool
    ready: bool
    voxel_size_m: float
    min_range_m: float
    max_range_m: float
    model_config: str
    model_bytes: int
    metrics: _containers.ScalarMap[str, float]
    min_points: int
    max_points: int
    confidence_threshold: float
    tiles: int
    def __init__(self, map_id: _Optional[str] = ..., version: _Optional[str] = ..., versions: _Optional[_Iterable[str]] = ..., loaded: _Optional[bool] = ..., ready: _Optional[bool] = ..., voxel_size_m: _Optional[float] = ..., min_range_m: _Optional[float] = ..., max_range_m: _Optional[float] = ..., model_config: _Optional[str] = ..., model_bytes: _Optional[int] = ..., metrics: _Optional[_Mapping[str, float]] = ..., min_points: _Optional[int] = ..., max_points: _Optional[int] = ..., confidence_threshold: _Optional[float] = ..., tiles: _Optional[int] = ...) -> None: ...

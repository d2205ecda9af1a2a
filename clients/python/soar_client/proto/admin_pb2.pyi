from soar_client.proto import localization_pb2 as _localization_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class LoadMapRequest(_message.Message):
    __slots__ = ("map_id", "version")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    version: str
    def __init__(self, map_id: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class LoadMapResponse(_message.Message):
    __slots__ = ("map",)
    MAP_FIELD_NUMBER: _ClassVar[int]
    map: _localization_pb2.MapInfo
    def __init__(self, map: _Optional[_Union[_localization_pb2.MapInfo, _Mapping]] = ...) -> None: ...

class UnloadMapRequest(_message.Message):
    __slots__ = ("map_id",)
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    def __init__(self, map_id: _Optional[str] = ...) -> None: ...

class UnloadMapResponse(_message.Message):
    __slots__ = ("was_loaded",)
    WAS_LOADED_FIELD_NUMBER: _ClassVar[int]
    was_loaded: bool
    def __init__(self, was_loaded: _Optional[bool] = ...) -> None: ...

class ReloadMapRequest(_message.Message):
    __slots__ = ("map_id",)
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    def __init__(self, map_id: _Optional[str] = ...) -> None: ...

class ReloadMapResponse(_message.Message):
    __slots__ = ("map", "swapped", "message")
    MAP_FIELD_NUMBER: _ClassVar[int]
    SWAPPED_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    map: _localization_pb2.MapInfo
    swapped: bool
    message: str
    def __init__(self, map: _Optional[_Union[_localization_pb2.MapInfo, _Mapping]] = ..., swapped: _Optional[bool] = ..., message: _Optional[str] = ...) -> None: ...

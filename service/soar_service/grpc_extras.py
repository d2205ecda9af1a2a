"""What grpcio does not do on its own: the service's errors as statuses, INVALID_ARGUMENT
for a message that does not parse, and reflection under grpc.reflection.v1 beside v1alpha
(all for grpc.aio).

- `StatusInterceptor` is the one place a `ServiceError` raised by any method becomes its
  status: the code, the message, and the trailing metadata the handler set (its
  x-request-id) plus retry-after-ms where the error has one. Handlers just raise.
- grpcio answers a request it cannot deserialize with INTERNAL ("Exception deserializing
  request!"), which reads as a server bug. The interceptor makes every method's
  deserializer hand an `Unparsable` marker to a wrapped behaviour, which aborts with
  INVALID_ARGUMENT naming the message type.
- grpcio-reflection serves only v1alpha; buf curl, grpcurl and newer grpc-js ask for v1
  first. The two protocols are the same messages under another package name, so v1 is the
  v1alpha servicer behind v1's method path, with v1's file descriptor in the pool.
"""

from __future__ import annotations

import inspect
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool
from grpc_reflection.v1alpha import reflection, reflection_pb2
from grpc_reflection.v1alpha._async import ReflectionServicer as AsyncReflectionServicer

from soar_service.errors import ServiceError

REFLECTION_V1 = "grpc.reflection.v1.ServerReflection"


class Unparsable:
    """What a tolerant deserializer returns for bytes that are not the message."""

    def __init__(self, type_name: str, error: Exception) -> None:
        self.message = f"request is not a valid {type_name} message: {error or type(error).__name__}"


def _tolerant(deserializer: Callable[[bytes], Any] | None) -> Callable[[bytes], Any] | None:
    if deserializer is None:
        return None
    type_name = getattr(getattr(deserializer, "__self__", None), "__name__", "protobuf")

    def deserialize(data: bytes) -> Any:
        try:
            return deserializer(data)
        except Exception as exc:  # DecodeError, or anything a custom deserializer raises
            return Unparsable(type_name, exc)

    return deserialize


async def abort(context: grpc.aio.ServicerContext, err: ServiceError) -> None:
    """End the call with ``err``'s status, keeping the trailing metadata already set."""
    trailing = tuple(context.trailing_metadata() or ())
    if err.retry_after_ms is not None:
        trailing += (("retry-after-ms", str(err.retry_after_ms)),)
    await context.abort(err.grpc_code, err.message, trailing_metadata=trailing)


async def _parsed(request: Any, context: grpc.aio.ServicerContext) -> Any:
    """``request``, or INVALID_ARGUMENT (the call aborted) for one that did not parse."""
    if isinstance(request, Unparsable):
        await context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
    return request


async def _each_parsed(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
    async for request in requests:
        # The stream cannot pair an unreadable message with a request id: it ends.
        yield await _parsed(request, context)


def _wrap(behavior: Callable[..., Any], request_streaming: bool) -> Callable[..., Any]:
    """``behavior`` with unparsable requests answered INVALID_ARGUMENT and its ServiceErrors
    as their statuses; a behaviour that streams its responses stays an async generator."""

    async def parsed(request: Any, context: grpc.aio.ServicerContext) -> Any:
        return _each_parsed(request, context) if request_streaming else await _parsed(request, context)

    if inspect.isasyncgenfunction(behavior):

        async def run_stream(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            request = await parsed(request, context)
            try:
                async for response in behavior(request, context):
                    yield response
            except ServiceError as err:
                await abort(context, err)

        return run_stream

    async def run(request: Any, context: grpc.aio.ServicerContext) -> Any:
        request = await parsed(request, context)
        try:
            return await behavior(request, context)
        except ServiceError as err:
            await abort(context, err)

    return run


class StatusInterceptor(grpc.aio.ServerInterceptor):
    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[Any]],
        details: grpc.HandlerCallDetails,
    ) -> Any:
        handler = await continuation(details)
        if handler is None or not hasattr(handler, "_replace"):
            return handler
        behaviors = {
            name: _wrap(fn, handler.request_streaming)
            for name in ("unary_unary", "unary_stream", "stream_unary", "stream_stream")
            if (fn := getattr(handler, name)) is not None
        }
        return handler._replace(request_deserializer=_tolerant(handler.request_deserializer), **behaviors)


def _register_v1_descriptor() -> None:
    """grpc/reflection/v1/reflection.proto in the default pool (v1alpha's, renamed)."""
    pool = descriptor_pool.Default()
    try:
        pool.FindServiceByName(REFLECTION_V1)
        return
    except KeyError:
        pass
    proto = descriptor_pb2.FileDescriptorProto()
    reflection_pb2.DESCRIPTOR.CopyToProto(proto)
    proto.name = "grpc/reflection/v1/reflection.proto"
    proto.package = "grpc.reflection.v1"
    for message in proto.message_type:
        for f in message.field:
            if f.type_name.startswith(".grpc.reflection.v1alpha."):
                f.type_name = f.type_name.replace(".v1alpha.", ".v1.", 1)
    for service in proto.service:
        for method in service.method:
            method.input_type = method.input_type.replace(".v1alpha.", ".v1.", 1)
            method.output_type = method.output_type.replace(".v1alpha.", ".v1.", 1)
    pool.Add(proto)


def enable_reflection(service_names: tuple[str, ...], server: grpc.aio.Server) -> None:
    """Reflection v1alpha and v1 over the same (asyncio) servicer; both list every name given."""
    _register_v1_descriptor()
    names = (*service_names, reflection.SERVICE_NAME, REFLECTION_V1)
    servicer = AsyncReflectionServicer(names)
    method = grpc.stream_stream_rpc_method_handler(
        servicer.ServerReflectionInfo,
        request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
        response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString,
    )
    server.add_generic_rpc_handlers(
        (
            grpc.method_handlers_generic_handler(reflection.SERVICE_NAME, {"ServerReflectionInfo": method}),
            grpc.method_handlers_generic_handler(REFLECTION_V1, {"ServerReflectionInfo": method}),
        )
    )

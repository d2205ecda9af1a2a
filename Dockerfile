# The SOAR localization service: the light runtime only (numpy, onnxruntime, gRPC, FastAPI);
# no torch, no open3d. Build from the repository root: docker build -t soar .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    SOAR_HOST=0.0.0.0 SOAR_LOG_FORMAT=json

WORKDIR /app
# The client package first (codec, generated gRPC code), then the root package without extras.
COPY clients/python /app/clients/python
RUN pip install /app/clients/python
COPY pyproject.toml README.md /app/
COPY model /app/model
COPY service /app/service
RUN pip install /app && rm -rf /app/model /app/service /app/clients

RUN useradd --uid 10001 --no-create-home soar
USER 10001
EXPOSE 50051 8080
# exec form: SIGTERM reaches the service, which drains requests in flight before it exits.
ENTRYPOINT ["soar", "serve"]

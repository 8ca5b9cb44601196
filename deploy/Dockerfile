# syntax=docker/dockerfile:1
# material-transfer: the release binary, the ONNX Runtime library of the `onnxruntime` PyPI wheel
# and the default bundle, on Debian slim, as a non-root user. Build from the repository root:
#   docker build -f deploy/Dockerfile -t material-transfer .

# The ONNX Runtime version of models/requirements.txt (a test checks they agree), and the sha256 of
# its PyPI wheel for CPython 3.11 on x86-64 (onnxruntime-1.32.0-cp311-cp311-manylinux_2_28_x86_64.whl);
# another platform passes its wheel's hash with --build-arg.
ARG ORT_VERSION=1.32.0
ARG ORT_WHEEL_SHA256=5a34fc4dfeb5a7b4a74c95dcba1e773d722abda720b474edf1b0c419dc6d163d

FROM rust:1.92-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
# Cargo.toml names the benchmark target, so its file must be there for cargo to read the manifest;
# build.rs embeds proto/openapi.yaml (GET /openapi.json).
COPY benches ./benches
COPY proto ./proto
COPY src ./src
RUN cargo build --release --locked --bin material-transfer \
    && cp target/release/material-transfer /material-transfer

# Only the shared library is taken from the wheel: the runtime image has no Python.
FROM python:3.11-slim-bookworm AS ort
ARG ORT_VERSION
ARG ORT_WHEEL_SHA256
WORKDIR /wheel
RUN pip download --no-cache-dir --no-deps --only-binary=:all: "onnxruntime==${ORT_VERSION}" \
    && printf '%s  %s\n' "${ORT_WHEEL_SHA256}" onnxruntime-*.whl > wheel.sha256 \
    && sha256sum -c wheel.sha256 \
    && python -m zipfile -e onnxruntime-*.whl unpacked \
    && mkdir /ort \
    && cp "unpacked/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}" /ort/

FROM debian:bookworm-slim
ARG ORT_VERSION
# curl for the health check; libstdc++ and libgcc for ONNX Runtime.
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates curl libgcc-s1 libstdc++6 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --system --uid 10001 --home-dir /app --shell /usr/sbin/nologin mt \
    && mkdir -p /data \
    && chown 10001:10001 /data
WORKDIR /app
COPY --from=build /material-transfer /usr/local/bin/material-transfer
COPY --from=ort /ort/ /opt/onnxruntime/
COPY models/bundles/default /app/models/bundles/default
# The binary finds ONNX Runtime through ORT_DYLIB_PATH (src/runtime/ort_env.rs); the bundle and
# data folder through MT_BUNDLE and MT_DATA_DIR. Bound to all interfaces, so any Host is accepted.
ENV ORT_DYLIB_PATH=/opt/onnxruntime/libonnxruntime.so.${ORT_VERSION} \
    MT_BUNDLE=/app/models/bundles/default \
    MT_DATA_DIR=/data \
    MT_BIND=0.0.0.0:8080
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8080
# The port from MT_BIND as the container runs (`docker run -e MT_BIND=0.0.0.0:9000` moves it).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["sh", "-c", "curl -fsS -o /dev/null \"http://127.0.0.1:${MT_BIND##*:}/health\" || exit 1"]
ENTRYPOINT ["material-transfer"]
CMD ["serve"]

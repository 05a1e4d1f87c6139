# The VXP retrieval service on CPU: `vxp serve` over an artifact folder (mounted read-only) and a store (a volume).
# Build from the repository root:  docker build -f docker/Dockerfile -t vxp-service .
# Not built or run on the development machines (no Docker there); kept minimal so it stays correct.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

# CPU-only torch (the TorchScript cloud encoder); its default wheel would pull the CUDA build. Then only what the
# service imports: the training side's dependencies (open3d, matplotlib, scipy) stay out of the image.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install "numpy>=1.26" "pillow>=10" "onnxruntime>=1.18" "faiss-cpu>=1.8" "fastapi>=0.110" \
       "uvicorn>=0.29" "pydantic>=2.6" "python-multipart>=0.0.9" "laspy>=2.5" "lazrs>=0.6"

WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY export ./export
COPY service ./service
RUN pip install --no-deps .

RUN useradd --create-home --uid 10001 vxp && mkdir -p /store /artifacts && chown vxp /store
USER vxp

ENV VXP_ARTIFACTS=/artifacts VXP_STORE=/store VXP_THREADS=4
VOLUME ["/store"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request, sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4).status != 200)"

# python -m service is `vxp serve` without the training package on the import path.
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]

# The VXP retrieval service on CPU: `vxp serve` over an artifact folder (mounted read-only) and a store (a volume).
# Build from the repository root:  docker build -f docker/Dockerfile -t vxp-service .
# Not built or run on the development machines (no Docker there); kept minimal so it stays correct.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1

# CPU-only torch (the TorchScript cloud encoder) first, as its default wheel would pull the CUDA build; then the
# service alone: `pip install .` resolves pyproject.toml's base dependencies (no extras), so the training side's
# (open3d, matplotlib, scipy, ...) and its code (model/, export/) stay out of the image.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /app
COPY pyproject.toml README.md ./
COPY service ./service
# The bottom package every side shares (atomic files, the host, the artifact manifest). The `vxp` command
# (vxp/cli.py) runs on the training package, which the image lacks, so its script is removed: the image runs
# `python -m service`.
COPY common ./common
RUN pip install . && rm /usr/local/bin/vxp

RUN useradd --create-home --uid 10001 vxp && mkdir -p /store /artifacts && chown vxp /store
USER vxp

ENV VXP_ARTIFACTS=/artifacts VXP_STORE=/store
VOLUME ["/store"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import urllib.request, sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4).status != 200)"

# python -m service is `vxp serve` without the `vxp` command line.
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]

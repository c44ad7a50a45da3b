# wqe with CPU torch: the image behind docker-compose.yml's dashboard and worker services.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# CPU-only torch first, so the package's torch requirement is already met and no CUDA build is pulled.
RUN pip install "torch>=2.4,<2.14" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY platform ./platform
COPY studies ./studies
COPY web ./web
RUN pip install .
# MuJoCo writes MUJOCO_LOG.TXT into the working folder: keep it out of /app.
WORKDIR /work
ENTRYPOINT ["platform"]
CMD ["--help"]

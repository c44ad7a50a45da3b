# wqe with CPU torch: the image behind docker-compose.yml's dashboard and worker services.
FROM python:3.11.11-slim-bookworm
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# CPU-only torch first, so the package's torch requirement is already met and no CUDA build is pulled.
RUN pip install "torch>=2.4,<2.14" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY platform ./platform
COPY studies ./studies
COPY web ./web
RUN pip install .
# Not root: a process of the image can write only its working folder and the checkpoints (the compose file's
# volume takes this folder's owner when it is first created).
RUN useradd --create-home --uid 10001 --user-group wqe && mkdir -p /work /checkpoints && chown wqe:wqe /work /checkpoints
USER wqe
# MuJoCo writes MUJOCO_LOG.TXT into the working folder: keep it out of /app.
WORKDIR /work
ENTRYPOINT ["platform"]
CMD ["--help"]

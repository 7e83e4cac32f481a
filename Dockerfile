# The image that `safehop deploy generate`'s compose and Kubernetes files run
# (image = "safehop:latest" in the hosts file). docs/deploy.md: building and loading it.
#
#   docker build -t safehop:latest .                  the runtime image (no video)
#   docker build --target video -t safehop:video .    with `safehop eval --video`
#   docker build --build-arg BASE=my-registry/python:3.11-slim -t safehop:latest .
#   docker build --build-arg TORCH_INDEX=https://mirror.example.org/whl/cpu ...
#   podman build works the same.
ARG BASE=python:3.11-slim
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
FROM ${BASE} AS runtime

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PATH=/opt/safehop/.venv/bin:$PATH

# a non-root user; its uid is the one the generated compose and Kubernetes files run as
# (deploy/generate.py: CONTAINER_UID), and it owns the state volume, which is also the
# working directory, so that `docker run IMAGE train` writes its run under the volume
RUN groupadd --system --gid 10001 safehop \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/safehop safehop \
    && install -d -o safehop -g safehop /var/lib/safehop

# the pinned torch, mujoco and numpy first, so that a code change does not download them
# again; setup.sh fails here, naming the index, where the CPU build of torch is unreachable.
# torch's C++ headers and test programs (180 MB) serve only builds of C++ extensions.
ARG TORCH_INDEX
WORKDIR /opt/safehop
COPY setup.sh ./
COPY requirements/ requirements/
RUN SAFEHOP_INSTALL=pins SAFEHOP_TORCH_INDEX="$TORCH_INDEX" ./setup.sh \
    && cd .venv/lib/python3*/site-packages/torch && rm -rf include test bin/test_*

# the install itself is setup.sh's, as in a checkout: `pip install .`, not editable
COPY . .
RUN SAFEHOP_INSTALL=image SAFEHOP_TORCH_INDEX="$TORCH_INDEX" ./setup.sh && rm -rf build *.egg-info

USER 10001:10001
WORKDIR /var/lib/safehop
VOLUME /var/lib/safehop
ENTRYPOINT ["safehop"]
CMD ["--help"]

# `safehop eval --video`: MuJoCo's offscreen rendering with Mesa's EGL (no GPU needed;
# OSMesa with MUJOCO_GL=osmesa) and the ffmpeg that imageio bundles
FROM runtime AS video
USER 0:0
ARG TORCH_INDEX
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgles2 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
RUN cd /opt/safehop \
    && SAFEHOP_INSTALL=image SAFEHOP_EXTRAS=video SAFEHOP_TORCH_INDEX="$TORCH_INDEX" ./setup.sh \
    && rm -rf build *.egg-info
ENV MUJOCO_GL=egl
USER 10001:10001

# the default target: the runtime image
FROM runtime

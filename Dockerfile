# The image that `safehop deploy generate`'s compose and Kubernetes files run
# (image = "safehop:latest" in the hosts file). docs/deploy.md: building and loading it.
#
#   docker build -t safehop:latest .            (podman build works the same)
#   docker build --build-arg BASE=my-registry/python:3.11-slim -t safehop:latest .
ARG BASE=python:3.11-slim
FROM ${BASE}

# MuJoCo's offscreen rendering for `safehop eval --video`: EGL with Mesa (no GPU needed);
# OSMesa with MUJOCO_GL=osmesa
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgles2 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MUJOCO_GL=egl \
    PATH=/opt/safehop/.venv/bin:$PATH
WORKDIR /opt/safehop

# torch first, from the file setup.sh installs it from, so that a code change does not
# download it again; setup.sh then finds it installed
COPY requirements/ requirements/
RUN python -m venv .venv && .venv/bin/pip install -q -r requirements/torch-cpu.txt

# the install itself is setup.sh's, as in a checkout: `pip install .`, not editable
COPY . .
RUN SAFEHOP_INSTALL=image ./setup.sh && rm -rf build *.egg-info

# a non-root user; its uid is the one the generated compose and Kubernetes files run as
# (deploy/generate.py: CONTAINER_UID), and it owns the state volume
RUN groupadd --system --gid 10001 safehop \
    && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/safehop safehop \
    && install -d -o safehop -g safehop /var/lib/safehop
USER 10001:10001
VOLUME /var/lib/safehop

ENTRYPOINT ["safehop"]
CMD ["--help"]

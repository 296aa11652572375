# Primitex service, CPU image: headless OpenGL through Mesa's EGL and the llvmpipe software rasteriser.
#
#   docker build -f docker/Dockerfile -t primitex:cpu .        (from the repository root)
#   docker run -p 8000:8000 -v primitex-data:/data primitex:cpu
#
# The install steps are the README's, verbatim ("System packages (headless OpenGL)" and "Quick start");
# tests/test_docker.py checks that they stay so and lints this file with hadolint. docs/deploy.md: how to run it.
FROM debian:bookworm-slim

# The README's system packages: Debian 12's Python 3.11 with venv, GLVND's EGL/GL dispatchers, Mesa's EGL
# vendor and llvmpipe.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3 python3-venv libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*

# Non-root: the service runs as primitex (uid 10001) and owns only /data (and its home, where Ray keeps a token).
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/primitex primitex \
    && mkdir -p /data \
    && chown primitex:primitex /data

WORKDIR /opt/primitex
COPY pyproject.toml README.md setup.sh ./
COPY service/ service/
COPY shaders/ shaders/

# The README's install command; then the optional extras (default: ray, for `--backend ray` and Ray nodes, and usd,
# for the service's ?format=usd;
# build with --build-arg PRIMITEX_EXTRAS= for the service alone).
ARG PRIMITEX_EXTRAS=ray,usd
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN ./setup.sh \
    && if [ -n "$PRIMITEX_EXTRAS" ]; then .venv/bin/pip install -e ".[$PRIMITEX_EXTRAS]"; fi

ENV PATH=/opt/primitex/.venv/bin:$PATH \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status != 200)"]
CMD ["primitex", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]

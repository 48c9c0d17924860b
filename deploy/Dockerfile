# One image for every VBT-MPC program (the router, each service, the tools); docker-compose.yml
# picks the command: `vbt router ...`, `vbt service NAME ...`, `vbt run ...`. docs/deploy.md says
# how to build it offline or from a mirror.
#
# Build arguments:
#   BASE            the base image, with Python 3.11 and venv (default python:3.11-slim)
#   TORCH_INDEX_URL where torch comes from (default PyTorch's CPU wheel index: PyPI's torch is a
#                   multi-GB CUDA build)
#   TORCH_WHEELS    set (to deploy/wheels, the folder of the build context that holds it): torch
#                   is installed from the wheel there (its own dependencies from the index)
#   VBT_GIT_COMMIT  the commit the image is built from, written into every recording's metadata
#
# Stages: `deps` (the dependencies, in /opt/venv), `build` (the code, a C compiler, and the generated
# C of the MPC, the EKF and the simulated arm compiled into the cache the services read), and the
# runtime image: the base, /opt/venv, the code and the compiled cache, and no compiler. Editing the
# code rebuilds the small layers only.
ARG BASE=python:3.11-slim

FROM ${BASE} AS deps
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_WHEELS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
WORKDIR /opt/vbt
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# Dependencies first, in a layer of their own, read from pyproject.toml alone: editing the code
# then reuses this layer instead of reinstalling torch. The version of torch is pyproject's.
COPY pyproject.toml ./
COPY deploy/wheels /tmp/wheels
RUN python -c "import re, tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
is_torch = lambda d: re.split(r'[^A-Za-z0-9._-]', d)[0].lower() == 'torch'; \
open('/tmp/torch.txt', 'w').write('\n'.join(filter(is_torch, deps))); \
open('/tmp/requirements.txt', 'w').write('\n'.join(d for d in deps if not is_torch(d)))" \
 && if [ -n "$TORCH_WHEELS" ]; then \
      pip install /tmp/wheels/torch-*.whl && pip install -r /tmp/torch.txt; \
    else \
      pip install --index-url "$TORCH_INDEX_URL" -r /tmp/torch.txt; \
    fi \
 && pip install -r /tmp/requirements.txt \
 && rm -rf /tmp/torch.txt /tmp/requirements.txt /tmp/wheels

FROM deps AS build
# A C compiler for this stage only: the generated C is compiled here, once, for every container.
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*
# The code, installed without dependencies and not editable: the installed copy carries the
# config (package vbt_config), the segmenter's weights and data.
COPY README.md ./
COPY shared ./shared
COPY services ./services
COPY config ./config
RUN pip install --no-deps . && rm -rf build ./*.egg-info
ENV VBT_MPC_CACHE_DIR=/opt/vbt/cache
# Fails the build if any library cannot be built (no container may run the slow path).
RUN python -m services.tools.codegen_cache --config config/compose.toml

FROM ${BASE}
ENV PYTHONUNBUFFERED=1 PATH=/opt/venv/bin:$PATH VBT_MPC_CACHE_DIR=/opt/vbt/cache \
    VBT_HEARTBEAT_FILE=/tmp/vbt-heartbeat
WORKDIR /opt/vbt
COPY --from=deps /opt/venv /opt/venv
# The code as the build stage installed it (pure Python: no compiler needed); config/ stays here
# too, for the `--config config/compose.toml` paths, relative to this folder. Recordings are
# written under /opt/vbt/runs: mount a volume there to keep them.
COPY README.md pyproject.toml ./
COPY shared ./shared
COPY services ./services
COPY config ./config
RUN pip install --no-deps . && rm -rf build ./*.egg-info ./shared ./services
COPY --from=build /opt/vbt/cache /opt/vbt/cache
COPY deploy/healthcheck.sh /usr/local/bin/vbt-healthcheck
# Last: a new commit changes this layer alone.
ARG VBT_GIT_COMMIT=unknown
ENV VBT_GIT_COMMIT=${VBT_GIT_COMMIT}
ENTRYPOINT ["vbt"]
CMD ["--help"]

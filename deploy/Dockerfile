# One image for every VBT-MPC program (the router, each service, the tools); docker-compose.yml
# picks the command: `vbt router ...`, `vbt service NAME ...`, `vbt run ...`.
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
WORKDIR /opt/vbt

# Dependencies first, in a layer of their own, read from pyproject.toml alone: editing the code
# then reuses this layer instead of reinstalling torch. torch comes from the CPU wheel index
# (PyPI's default torch is a multi-GB CUDA build); the version is pyproject's (torch==2.13.0), and
# the second install finds it satisfied.
COPY pyproject.toml ./
RUN python -c "import re, tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
is_torch = lambda d: re.split(r'[^A-Za-z0-9._-]', d)[0].lower() == 'torch'; \
open('/tmp/torch.txt', 'w').write('\n'.join(filter(is_torch, deps))); \
open('/tmp/requirements.txt', 'w').write('\n'.join(d for d in deps if not is_torch(d)))" \
 && pip install --index-url https://download.pytorch.org/whl/cpu -r /tmp/torch.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/torch.txt /tmp/requirements.txt

# Then the code, installed without dependencies and not editable: the installed copy carries the
# config (package vbt_config), the segmenter's weights and data; config/ stays here too, for the
# `--config config/compose.toml` paths, relative to this folder.
COPY README.md ./
COPY shared ./shared
COPY services ./services
COPY config ./config
RUN pip install --no-deps . && rm -rf build ./*.egg-info

# Recordings are written under /opt/vbt/runs: mount a volume there to keep them.
ENTRYPOINT ["vbt"]
CMD ["--help"]

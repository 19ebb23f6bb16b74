# CPU image by default. For CUDA:  docker build --build-arg TORCH_SPEC=torch -t clad:cuda .
# (PyPI's Linux torch wheel is CUDA-enabled; run it with --gpus all.)
FROM python:3.11-slim

ARG TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg

WORKDIR /opt/clad
RUN pip install ${TORCH_SPEC}

COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY pipeline ./pipeline
COPY clad ./clad
RUN pip install '.[text]'

# Stores, raw data and runs are mounted here: docker run -v "$PWD:/work" clad:cpu clad-data info
WORKDIR /work
CMD ["clad-data", "--help"]

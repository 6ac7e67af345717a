# The image of every Ray pod of the KubeRay RayJob: Ray 2.60.0 on Python 3.11 with the
# project and its pinned dependencies installed, so the job needs no working-dir upload.
#
#   docker build -f deploy/kuberay/Dockerfile -t $REGISTRY/decadqn:0.1.0 . && docker push $REGISTRY/decadqn:0.1.0
#   docker build -f deploy/kuberay/Dockerfile -t $REGISTRY/decadqn:0.1.0-gpu \
#     --build-arg BASE=rayproject/ray:2.60.0-py311-gpu --build-arg JAX_EXTRA=cuda12 .
ARG BASE=rayproject/ray:2.60.0-py311
FROM ${BASE}
ARG JAX_EXTRA=""
WORKDIR /home/ray/decadqn
COPY --chown=ray:users pyproject.toml constraints.txt README.md ./
COPY --chown=ray:users decadqn_core decadqn_core
COPY --chown=ray:users decadqn_files decadqn_files
COPY --chown=ray:users services services
COPY --chown=ray:users proto proto
COPY --chown=ray:users configs configs
COPY --chown=ray:users deploy deploy
RUN pip install --no-cache-dir -c constraints.txt -e . \
 && if [ -n "$JAX_EXTRA" ]; then \
      pip install --no-cache-dir -c constraints.txt "jax[$JAX_EXTRA]==$(python -c 'import jax; print(jax.__version__)')"; \
    fi \
 && python -c "import ray, services.launch.sweep; assert ray.__version__ == '2.60.0', ray.__version__"
# Sweep runs resolve presets (configs/) relative to the package; entrypoints run from here.
ENV PYTHONUNBUFFERED=1

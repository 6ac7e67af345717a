# A KubeRay RayJob that runs a decadqn sweep on its own Ray cluster and tears it down.
#
# The images are parameters: build them, push them to a registry the cluster pulls from,
# and substitute their names when applying (${DECADQN_IMAGE} and ${DECADQN_IMAGE_GPU} are
# the only variables in this file):
#
#   export DECADQN_IMAGE=registry.example.com/team/decadqn:0.1.0 DECADQN_IMAGE_GPU=registry.example.com/team/decadqn:0.1.0-gpu
#   docker build -f deploy/kuberay/Dockerfile -t $DECADQN_IMAGE . && docker push $DECADQN_IMAGE
#   docker build -f deploy/kuberay/Dockerfile -t $DECADQN_IMAGE_GPU \
#     --build-arg BASE=rayproject/ray:2.60.0-py311-gpu --build-arg JAX_EXTRA=cuda12 . && docker push $DECADQN_IMAGE_GPU
#   kubectl create secret generic decadqn-ray-token --from-literal=auth_token="$(openssl rand -hex 32)"
#   envsubst '$DECADQN_IMAGE $DECADQN_IMAGE_GPU' < deploy/kuberay/rayjob.yaml | kubectl apply -f -
#   kubectl logs -f job/decadqn-sweep-paper-overcooked-v2     # the submitter: the sweep's output
#
# Runs write to the shared volume /runs (sweep directory, curves, summaries, Prometheus
# discovery files); `decadqn report /runs/sweeps/paper_overcooked_v2` reads it afterwards.
# Every Ray pod exports Ray's metrics on port 8080 ("metrics"); decadqn's run exporters bind
# 0.0.0.0 on free ports (several runs share a pod) and announce their pod IP in
# /runs/prometheus_sd. The PodMonitor below scrapes Ray's port; the ScrapeConfig the runs'
# exporters, from those discovery files (the Prometheus pod mounts the PVC read-only at
# /runs). The metrics are not authenticated: the NetworkPolicy admits only this job's pods
# and Prometheus (see docs/observability.md).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: decadqn-runs
  labels:
    app.kubernetes.io/name: decadqn
spec:
  # Every pod writes run directories here: needs a ReadWriteMany storage class (NFS, CephFS, ...).
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: decadqn-sweep-paper-overcooked-v2
  labels:
    app.kubernetes.io/name: decadqn
spec:
  entrypoint: >-
    python -m services.cli sweep /home/ray/decadqn/configs/sweeps/paper_overcooked_v2.yaml
    --out /runs/sweeps/paper_overcooked_v2
  # The project is in the image; the job runs from its directory, no upload.
  runtimeEnvYAML: |
    env_vars:
      PYTHONUNBUFFERED: "1"
      RAY_JOB_STOP_WAIT_TIME_S: "600"  # as deploy/ray/runtime_env.yaml: the stop checkpoints first
      DECADQN_PROM_SD_DIR: /runs/prometheus_sd
      DECADQN_METRICS_HOST: 0.0.0.0
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  # The submitter talks to the head's dashboard, which wants Ray's auth token.
  submitterPodTemplate:
    metadata:
      labels: {app.kubernetes.io/name: decadqn, app.kubernetes.io/component: submitter}
    spec:
      restartPolicy: Never
      containers:
        - name: submitter
          image: ${DECADQN_IMAGE}
          env:
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: decadqn-ray-token, key: auth_token}}
          resources:
            requests: {cpu: 200m, memory: 512Mi}
  rayClusterSpec:
    rayVersion: "2.60.0"
    # Token authentication through KubeRay (v1.5.1+): the operator sets RAY_AUTH_MODE and
    # RAY_AUTH_TOKEN (from this secret, key auth_token) on every Ray container and uses the
    # token for its own calls to the head's dashboard (the job's status), which a token
    # injected only through the pods' env would leave refused.
    authOptions:
      mode: token
      secretName: decadqn-ray-token
    headGroupSpec:
      rayStartParams:
        dashboard-host: 0.0.0.0
        metrics-export-port: "8080"
        # The head runs the sweep's driver only; the runs go to the worker groups.
        num-cpus: "0"
      template:
        metadata:
          labels: {app.kubernetes.io/name: decadqn, app.kubernetes.io/component: ray-head}
        spec:
          containers:
            - name: ray-head
              image: ${DECADQN_IMAGE}
              workingDir: /home/ray/decadqn
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8080, name: metrics}
              env: &ray-env
                - name: POD_IP
                  valueFrom: {fieldRef: {fieldPath: status.podIP}}
                - name: DECADQN_METRICS_ADVERTISE_HOST
                  value: $(POD_IP)
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts: &runs-mount
                - {name: runs, mountPath: /runs}
          volumes: &runs-volume
            - name: runs
              persistentVolumeClaim: {claimName: decadqn-runs}
    workerGroupSpecs:
      # CPU runs (sweeps submitted with --num-gpus 0) and the actors of local/cluster-mode runs.
      - groupName: cpu
        replicas: 2
        minReplicas: 0
        maxReplicas: 16
        rayStartParams:
          metrics-export-port: "8080"
        template:
          metadata:
            labels: {app.kubernetes.io/name: decadqn, app.kubernetes.io/component: ray-worker-cpu}
          spec:
            containers:
              - name: ray-worker
                image: ${DECADQN_IMAGE}
                workingDir: /home/ray/decadqn
                ports:
                  - {containerPort: 8080, name: metrics}
                env: *ray-env
                resources:
                  requests: {cpu: "8", memory: 32Gi}
                  limits: {cpu: "8", memory: 32Gi}
                volumeMounts: *runs-mount
            volumes: *runs-volume
      # One GPU per pod: the fused runs of the paper sweeps (resources.num_gpus: 1) and the
      # learners of cluster-mode runs.
      - groupName: gpu-learners
        replicas: 4
        minReplicas: 0
        maxReplicas: 32
        rayStartParams:
          metrics-export-port: "8080"
          num-gpus: "1"
        template:
          metadata:
            labels: {app.kubernetes.io/name: decadqn, app.kubernetes.io/component: ray-worker-gpu}
          spec:
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
            containers:
              - name: ray-worker
                image: ${DECADQN_IMAGE_GPU}
                workingDir: /home/ray/decadqn
                ports:
                  - {containerPort: 8080, name: metrics}
                env: *ray-env
                resources:
                  requests: {cpu: "4", memory: 32Gi, nvidia.com/gpu: 1}
                  limits: {cpu: "4", memory: 32Gi, nvidia.com/gpu: 1}
                volumeMounts: *runs-mount
            volumes: *runs-volume
---
# For the Prometheus Operator: Ray's metrics of every pod of the job's cluster (port "metrics").
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: decadqn-ray
  labels:
    app.kubernetes.io/name: decadqn
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: decadqn
  podMetricsEndpoints:
    - port: metrics
      interval: 15s
---
# For the Prometheus Operator: the runs' own exporters, from the discovery files they write
# to the shared volume. The Prometheus resource must mount the PVC decadqn-runs read-only at
# /runs (spec.volumes / spec.volumeMounts).
apiVersion: monitoring.coreos.com/v1alpha1
kind: ScrapeConfig
metadata:
  name: decadqn-runs
  labels:
    app.kubernetes.io/name: decadqn
spec:
  fileSDConfigs:
    - files: [/runs/prometheus_sd/*.json]
      refreshInterval: 30s
  scrapeInterval: 15s
---
# /metrics (Ray's and the runs') carries no token: only this job's pods (Ray, gRPC),
# Prometheus (namespace "monitoring", pods labelled app.kubernetes.io/name: prometheus) and
# the KubeRay operator (its Helm chart's label, any namespace; to the head's dashboard port
# only: it reads the job's status there, and without it the RayJob never ends and
# shutdownAfterJobFinishes never frees the pods) may connect to its pods. Adjust both
# selectors to your installation.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: decadqn-ingress
  labels:
    app.kubernetes.io/name: decadqn
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: decadqn
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: decadqn
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
          podSelector:
            matchLabels:
              app.kubernetes.io/name: prometheus
      ports:
        - {protocol: TCP, port: 8080}
        - {protocol: TCP, port: 1024, endPort: 65535}
    - from:
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              app.kubernetes.io/name: kuberay-operator
      ports:
        - {protocol: TCP, port: 8265}

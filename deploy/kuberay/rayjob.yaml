# A KubeRay RayJob that runs a decadqn sweep on its own Ray cluster and tears it down.
#
#   docker build -f deploy/kuberay/Dockerfile -t decadqn:0.1.0 .            # CPU pods
#   docker build -f deploy/kuberay/Dockerfile -t decadqn:0.1.0-gpu \
#     --build-arg BASE=rayproject/ray:2.60.0-py311-gpu --build-arg JAX_EXTRA=cuda12 .
#   kubectl create secret generic decadqn-ray-token --from-literal=token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay/rayjob.yaml
#   kubectl logs -f job/decadqn-sweep-paper-overcooked-v2     # the submitter: the sweep's output
#
# Runs write to the shared volume /runs (sweep directory, curves, summaries, Prometheus
# discovery files); `decadqn report /runs/sweeps/paper_overcooked_v2` reads it afterwards.
# Every Ray pod exports Ray's metrics on port 8080 ("metrics"); decadqn's run exporters bind
# 0.0.0.0 on free ports and announce their pod IP in /runs/prometheus_sd (see
# docs/observability.md for the Prometheus side).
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
      DECADQN_PROM_SD_DIR: /runs/prometheus_sd
      DECADQN_METRICS_HOST: 0.0.0.0
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  # The submitter talks to the head's dashboard, which wants Ray's auth token.
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: submitter
          image: decadqn:0.1.0
          env:
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: decadqn-ray-token, key: token}}
          resources:
            requests: {cpu: 200m, memory: 512Mi}
  rayClusterSpec:
    rayVersion: "2.60.0"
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
              image: decadqn:0.1.0
              workingDir: /home/ray/decadqn
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 10001, name: client}
                - {containerPort: 8080, name: metrics}
              env: &ray-env
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: decadqn-ray-token, key: token}}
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
                image: decadqn:0.1.0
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
                image: decadqn:0.1.0-gpu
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

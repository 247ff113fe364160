# HyWorldVLA pre-training on Kubernetes: 2 nodes × 16 GPUs as an Indexed Job (one pod per node,
# completion index = node rank) behind a headless Service, so pod `hyworld-0` is reachable as
# `hyworld-0.hyworld` (the coordinator) and every pod as `<hostname>.hyworld` (the ring).
# Pod 0 also runs the coordinator. Every pod starts one worker per GPU and restarts a worker that
# dies (the coordinator then resumes the job from the last committed checkpoint); a pod that
# fails is replaced with the same index (backoffLimitPerIndex), and its workers register again.
#   kubectl create secret generic hyworld-token --from-literal=token=$(openssl rand -hex 16)
#   kubectl apply -f ops/k8s/hyworld-indexed-job.yaml
# The image must hold the `hyworld` binary (built with --features cuda) and configs/.
apiVersion: v1
kind: Service
metadata:
  name: hyworld
spec:
  clusterIP: None          # headless: DNS records for the pods, no load balancing
  selector:
    job-name: hyworld
  ports:
    - name: coordinator
      port: 29400
    - name: metrics
      port: 29401
---
apiVersion: batch/v1
kind: Job
metadata:
  name: hyworld
spec:
  completionMode: Indexed
  completions: 2           # cluster.nodes
  parallelism: 2
  backoffLimitPerIndex: 3  # a failed pod is recreated with the same index this often
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app: hyworld
    spec:
      subdomain: hyworld   # = the Service name: gives pods <hostname>.hyworld DNS names
      restartPolicy: Never
      containers:
        - name: hyworld
          image: hyworld:latest
          imagePullPolicy: IfNotPresent
          workingDir: /opt/hyworld
          env:
            - name: HYWORLD_CONFIG
              value: configs/pretrain-2x16.toml
            - name: WORKERS_PER_NODE
              value: "16"  # cluster.workers_per_node = GPUs per pod
            - name: HYWORLD_TOKEN
              valueFrom:
                secretKeyRef:
                  name: hyworld-token
                  key: token
            - name: MASTER_ADDR
              value: hyworld-0.hyworld
            - name: MASTER_PORT
              value: "29400"
            - name: HYWORLD_WORKER_RESTARTS
              value: "3"
          command: ["/bin/bash", "-c"]
          args:
            - |
              set -euo pipefail
              export NODE_RANK=$JOB_COMPLETION_INDEX
              export HYWORLD_RING_HOST="$(hostname).hyworld"
              pids=()
              if [ "$JOB_COMPLETION_INDEX" = 0 ]; then
                hyworld coordinator --config "$HYWORLD_CONFIG" \
                  --listen "0.0.0.0:$MASTER_PORT" --metrics-listen "0.0.0.0:$((MASTER_PORT + 1))" &
                pids+=($!)
              fi
              for i in $(seq 0 $((WORKERS_PER_NODE - 1))); do
                (
                  export LOCAL_RANK=$i
                  tries=0
                  until hyworld worker; do
                    status=$?
                    if [ "$status" = 3 ]; then exit 3; fi
                    tries=$((tries + 1))
                    if [ "$tries" -gt "$HYWORLD_WORKER_RESTARTS" ]; then exit 1; fi
                    sleep 1
                  done
                ) &
                pids+=($!)
              done
              for pid in "${pids[@]}"; do wait "$pid"; done
          ports:
            - containerPort: 29400
            - containerPort: 29401
          resources:
            limits:
              nvidia.com/gpu: 16

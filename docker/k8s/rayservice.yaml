# KubeRay RayService: the same FastAPI app as vadv2-serve, in autoscaled Ray Serve replicas.
# Needs the KubeRay operator (>= 1.1); image built from docker/Dockerfile --target ray.
#   kubectl apply -f docker/k8s/rayservice.yaml
#   kubectl port-forward svc/vadv2-serve-svc 8000   # KubeRay's Serve service, then POST /plan
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: vadv2
spec:
  # Arguments are those of vadv2.service.ray_serve.app_builder: deployment options, or service
  # settings passed to each replica as VADV2_* (validated before any replica starts).
  serveConfigV2: |
    applications:
      - name: vadv2
        import_path: vadv2.service.ray_serve:app_builder
        route_prefix: /
        args:
          min_replicas: 1
          max_replicas: 8
          target_ongoing_requests: 2
          max_ongoing_requests: 8
          max_queued_requests: 32
          threads: 2
          max_batch_size: 1
  rayClusterConfig:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true  # worker pods follow the replicas Serve asks for
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # no replicas on the head: it runs the controller and proxy
        dashboard-host: "0.0.0.0"
      template:
        spec:
          containers:
            - name: ray-head
              image: vadv2-serve-ray:latest
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8000, name: serve}
              resources:
                requests: {cpu: "1", memory: 2Gi}
                limits: {cpu: "1", memory: 2Gi}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: vadv2-serve-ray:latest
                resources:
                  # 4 CPUs = two replicas of 2 threads each
                  requests: {cpu: "4", memory: 4Gi}
                  limits: {cpu: "4", memory: 4Gi}

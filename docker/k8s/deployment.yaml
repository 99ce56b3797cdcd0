# Plain Kubernetes, for teams without Ray: Deployment + Service + HorizontalPodAutoscaler.
# kubectl apply -f docker/k8s/deployment.yaml   (image built from docker/Dockerfile --target runtime)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vadv2-serve
  labels: {app: vadv2-serve}
spec:
  replicas: 2
  selector:
    matchLabels: {app: vadv2-serve}
  template:
    metadata:
      labels: {app: vadv2-serve}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/path: /metrics
        prometheus.io/port: "8000"
    spec:
      terminationGracePeriodSeconds: 40  # the service drains its queue for up to 30 s
      containers:
        - name: vadv2-serve
          image: vadv2-serve:latest
          ports: [{containerPort: 8000, name: http}, {containerPort: 8001, name: grpc}]
          env:
            - {name: VADV2_THREADS, value: "2"}
            - {name: VADV2_MAX_QUEUE_SIZE, value: "64"}
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
---
apiVersion: v1
kind: Service
metadata:
  name: vadv2-serve
spec:
  selector: {app: vadv2-serve}
  ports: [{port: 80, targetPort: http, name: http}, {port: 8001, targetPort: grpc, name: grpc}]
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vadv2-serve
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: vadv2-serve}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}

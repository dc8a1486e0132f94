apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vips-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: vips-server
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # The model thread keeps CPU busy in proportion to load.
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300

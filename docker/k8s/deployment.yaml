apiVersion: apps/v1
kind: Deployment
metadata:
  name: vips-server
  labels:
    app.kubernetes.io/name: vips-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: vips-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vips-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # Longer than VIPS_DRAIN_TIMEOUT, so SIGTERM can drain in-flight requests.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: vips-server
          image: vips-server:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          env:
            - name: VIPS_LISTEN
              value: "0.0.0.0:50051"
            - name: VIPS_METRICS_LISTEN
              value: "0.0.0.0:9090"
            - name: VIPS_CACHE_DIR
              value: /var/lib/vips/rigs
            - name: VIPS_CACHE_BYTES
              value: "536870912"
            - name: VIPS_MAX_IN_FLIGHT
              value: "64"
            - name: VIPS_DRAIN_TIMEOUT
              value: "30s"
            - name: VIPS_LOG_FORMAT
              value: json
            # - name: VIPS_AUTH_TOKEN
            #   valueFrom: {secretKeyRef: {name: vips-auth, key: token}}
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          # grpc.health.v1 is NOT_SERVING until the warmup sample is done.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          volumeMounts:
            - name: rigs
              mountPath: /var/lib/vips
      volumes:
        # Node-local rig cache; survives container restarts. Rigs are content-addressed and
        # clients re-upload on NOT_FOUND, so losing it only costs an upload.
        - name: rigs
          emptyDir:
            sizeLimit: 5Gi

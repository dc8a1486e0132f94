apiVersion: v1
kind: Service
metadata:
  name: vips-server
  labels:
    app.kubernetes.io/name: vips-server
spec:
  selector:
    app.kubernetes.io/name: vips-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
# Headless twin for client-side (per-call) load balancing: gRPC keeps one HTTP/2 connection,
# so a ClusterIP balances connections, not calls. Point clients or an L7 proxy at this name.
apiVersion: v1
kind: Service
metadata:
  name: vips-server-headless
  labels:
    app.kubernetes.io/name: vips-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: vips-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc

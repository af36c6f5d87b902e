# ClusterIP Service: gRPC and metrics. gRPC keeps one HTTP/2 connection per client, so a
# ClusterIP spreads connections, not requests; clients that want per-request balancing
# use the headless Service below (dns:///vla-attc-headless:50051 with round_robin).
apiVersion: v1
kind: Service
metadata:
  name: vla-attc
  labels:
    app.kubernetes.io/name: vla-attc
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: vla-attc
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
---
# Headless Service: DNS returns every ready pod's IP, for client-side load balancing.
apiVersion: v1
kind: Service
metadata:
  name: vla-attc-headless
  labels:
    app.kubernetes.io/name: vla-attc
    app.kubernetes.io/component: headless
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: vla-attc
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc

# Headless: one DNS name per replica pod (soar-0.soar.<namespace>.svc.cluster.local, ...),
# which the router resolves slot by slot. Only ready pods are published.
apiVersion: v1
kind: Service
metadata:
  name: soar
  labels: {app: soar}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector: {app: soar}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 8080, targetPort: http}
---
# What clients talk to: the routers, which send each map id to its replica.
apiVersion: v1
kind: Service
metadata:
  name: soar-router
  labels: {app: soar-router}
spec:
  selector: {app: soar-router}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 8080, targetPort: http}

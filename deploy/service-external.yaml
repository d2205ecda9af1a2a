# The entry from outside the cluster: the routers behind a cloud load balancer (TCP, so gRPC
# streams and HTTP/2 pass through untouched; the router does the per-map routing). Clusters
# with the Gateway API can use deploy/gateway-example.yaml instead (not in the kustomization).
# externalTrafficPolicy Local keeps the client's address in the router's logs.
apiVersion: v1
kind: Service
metadata:
  name: soar-external
  labels: {app: soar-router}
spec:
  type: LoadBalancer
  externalTrafficPolicy: Local
  selector: {app: soar-router}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 80, targetPort: http}

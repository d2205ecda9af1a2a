# Headless: the nginx router below resolves every replica and hashes map ids onto them.
apiVersion: v1
kind: Service
metadata:
  name: soar
  labels: {app: soar}
spec:
  clusterIP: None
  selector: {app: soar}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: http, port: 8080, targetPort: http}

# An example entry through the Gateway API (gateway.networking.k8s.io/v1), for clusters that
# run a Gateway controller: gRPC and REST to the routers, which keep the per-map routing.
# Not in the kustomization (its kinds need the Gateway API CRDs); apply it beside it:
#   kubectl apply -f deploy/gateway-example.yaml
# The Gateway's class and listeners are the cluster's; TLS terminates at the Gateway.
apiVersion: gateway.networking.k8s.io/v1
kind: Gateway
metadata:
  name: soar
spec:
  gatewayClassName: example          # the cluster's GatewayClass
  listeners:
    - name: https
      protocol: HTTPS
      port: 443
      tls:
        mode: Terminate
        certificateRefs: [{name: soar-tls}]
---
apiVersion: gateway.networking.k8s.io/v1
kind: GRPCRoute
metadata:
  name: soar-grpc
spec:
  parentRefs: [{name: soar, sectionName: https}]
  rules:
    - matches:
        - method: {service: soar.v1.LocalizationService}
        - method: {service: grpc.health.v1.Health}
      backendRefs: [{name: soar-router, port: 50051}]
---
apiVersion: gateway.networking.k8s.io/v1
kind: HTTPRoute
metadata:
  name: soar-http
spec:
  parentRefs: [{name: soar, sectionName: https}]
  rules:
    - matches: [{path: {type: PathPrefix, value: /v1/maps}}]
      backendRefs: [{name: soar-router, port: 8080}]
      # A LocalizeStream or a large upload outlives the default request timeout of some controllers.
      timeouts: {request: 60s}

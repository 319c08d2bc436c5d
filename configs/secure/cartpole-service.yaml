# Secure profile for the cart-pole sidecar: mutual TLS on loopback and an access-control list whose
# subjects are certificate common names (default deny). Use it with the plant config:
#   python -m filter.tls configs/secure/certs sidecar policy robot monitor    # once; keys stay out of git
#   safety-filter serve configs/cartpole.yaml --service configs/secure/cartpole-service.yaml
#   safety-filter ping  configs/cartpole.yaml --service configs/secure/cartpole-service.yaml --identity policy
# Paths are relative to this file.
service:
  robot: cartpole
  mode: peer
  listen: ["tls/127.0.0.1:7448"]
  deadline: 0.02                    # s
  tls:                              # the sidecar's own identity (CN=sidecar)
    ca: certs/ca.pem
    cert: certs/sidecar.pem
    key: certs/sidecar.key
  policy_identities: [policy]       # may put on cmd/raw, query filter, hold alive/policy/**
  robot_identities: [robot]         # may put on state, subscribe to cmd/safe
  monitor_identities: [monitor]     # may read status and design

"""The descrl.v1 protocol: messages and gRPC stubs generated from proto/ at build time."""

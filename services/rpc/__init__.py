"""gRPC plumbing shared by the services: auth, TLS, health, retries; where services are found; stub generation."""

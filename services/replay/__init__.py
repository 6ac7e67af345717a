"""Replay service: gRPC server of fixed-length sequences in numpy ring buffers, and its client."""
